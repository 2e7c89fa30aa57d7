"""GPU diagnosis of hall:50M's PLOC tree (SAH 4986 against 77 at 20M): Dr.Jit's sort,
prefix sum and compress against numpy at large sizes, then the Morton order and the trees."""
import sys, time, pathlib, numpy as np
sys.path[:0] = ["src", "."]
from travlab import plugin
plugin.use_variant("cuda_ad_rgb")
import drjit as dr
from drjit.cuda import UInt64, UInt32, Bool
rng = np.random.default_rng(1)
for n in [int(x) for x in sys.argv[1:]]:
    c = rng.integers(0, 2**63 - 1, n, dtype=np.uint64)
    c[rng.integers(0, n, n // 4)] = c[0]
    t0 = time.time(); p = dr.argsort(UInt64(c)).numpy(); t1 = time.time()
    s = c[p]
    bad = int(np.count_nonzero(s[1:] < s[:-1]))
    isperm = bool(np.array_equal(np.sort(p), np.arange(n)))
    d = (c & 255).astype(np.uint32)
    perm = dr.detail.block_mkperm(UInt32(d), n, 256).numpy()
    ok_mk = np.array_equal(perm, np.argsort(d, kind="stable"))
    mk_sorted = int(np.count_nonzero(d[perm][1:] < d[perm][:-1]))
    ps = dr.prefix_sum(UInt32(np.ones(n, np.uint32))).numpy()
    m = rng.random(n) < 0.7
    cp = dr.compress(Bool(m)).numpy()
    print(f"n={n}: argsort out of order {bad} perm {isperm} stable==numpy {np.array_equal(p, np.argsort(c, kind='stable'))} ({t1-t0:.2f} s); "
          f"mkperm stable {ok_mk} out of order {mk_sorted}; prefix_sum {np.array_equal(ps, np.arange(n, dtype=np.uint32))}; "
          f"compress {np.array_equal(cp, np.flatnonzero(m))}", flush=True)
from travlab.scenes.search import resolve
ref = resolve("hall:50M")
path = pathlib.Path(ref.xml_path).parent / "meshes" / "hall.ply"
data = path.read_bytes()
h = data.index(b"end_header\n") + 11
head = data[:h].decode()
nv = int(head.split("element vertex ")[1].split()[0]); nf = int(head.split("element face ")[1].split()[0])
v = np.frombuffer(data, np.float32, nv * 3, h).reshape(-1, 3).copy()
f = np.frombuffer(data, np.dtype([("n", "u1"), ("i", "<i4", 3)]), nf, h + nv * 12)["i"].astype(np.uint32)
del data
print("loaded", v.shape, f.shape, flush=True)
from travlab.drjit_kernels.build.device_prims import sorted_primitives
from travlab import drjit_kernels as dk
for nsub in (20_000_000, 30_000_000, 40_000_000, nf):
    ff = f[:nsub]
    ids, lo, hi, codes, kept = sorted_primitives(v, ff)
    cc = codes.numpy()
    print(f"{nsub}: morton out of order {int(np.count_nonzero(cc[1:] < cc[:-1]))}, ids perm {np.array_equal(np.sort(ids.numpy()), np.arange(nsub))}", flush=True)
    for b in ("ploc", "lbvh"):
        t0 = time.time(); bvh = dk.build(v, ff, builder=b, cache=False)
        print(f"  {b}: {time.time()-t0:.1f} s SAH {bvh.sah_cost:.1f} depth {bvh.depth}", flush=True)
