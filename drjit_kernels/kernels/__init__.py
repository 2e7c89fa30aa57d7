"""The traversal kernels: loops (while_while, if_if, cwbvh8), the node step of each
layout, the ray-box and ray-triangle tests, lane state and persistent lanes."""
