"""Dr.Jit 1.5, LLVM: ``dr.reshape(..., shrink=True)`` of a ``dr.ravel`` result that is not yet
evaluated returns memory the ravel's scatters never wrote (garbage); with ``dr.eval`` first it
returns the right prefix. drjit_kernels.kernels.packet.packet_results evaluates first."""
import drjit as dr
from drjit.llvm.ad import ArrayXf, Float

K, lanes, n = 4, 5, 18
parts = [dr.arange(Float, lanes) * 10 + j for j in range(K)]

flat = dr.ravel(ArrayXf(*parts))
print("shrunk before eval:", dr.reshape(Float, flat, n, shrink=True))      # garbage

flat = dr.ravel(ArrayXf(*parts))
dr.eval(flat)
print("shrunk after eval: ", dr.reshape(Float, flat, n, shrink=True))      # 0, 1, 2, 3, 10, 11, ...
