"""Device layouts: how a BVH and its triangles are laid out in memory for the kernels.

    bvh2     the 2012 kernels' 64-byte two-child node and Woop triangle records (bvh2.py)
    cwbvh8   the 80-byte compressed 8-wide node of Ylitie et al. 2017 (cwbvh8.py)
"""
