"""mesh=: the fast and certified grids split over a jax.sharding.Mesh give the same result as on
one device. Run in a subprocess with 4 fake CPU devices (XLA_FLAGS must be set before jax is
imported)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, numpy as np, jax, jaxctcr
    from jax.sharding import Mesh
    from jaxctcr._maps.fastgrid import fast_rightmost_grid
    assert len(jax.devices()) == 4, jax.devices()
    rig = jaxctcr.cart_pendulum()
    pts = jaxctcr.delay_grid(2, np.linspace(0, 0.18, 37), np.linspace(0, 0.17, 29))[0]
    mesh = Mesh(np.array(jax.devices()), ("points",))
    mesh2 = Mesh(np.array(jax.devices()).reshape(2, 2), ("a", "b"))
    out = {}
    for mode in ("fast", "certified"):
        ref = fast_rightmost_grid(rig, pts, mode=mode, coarse_stride=(4, 4), chunk=512)
        for name, m in (("1d", mesh), ("2d", mesh2)):
            got = fast_rightmost_grid(rig, pts, mode=mode, coarse_stride=(4, 4), chunk=512, mesh=m)
            # candidates: every tracked root (in fast mode nothing is certified, roots are NaN)
            same_nan = bool(np.array_equal(np.isnan(ref.candidates), np.isnan(got.candidates))
                            and np.array_equal(np.isnan(ref.roots), np.isnan(got.roots)))
            diff = float(np.nanmax(np.abs(ref.candidates - got.candidates)))
            out[mode + "_" + name] = dict(diff=diff, same_nan=same_nan, devices=got.info["devices"],
                                          nu=bool(np.array_equal(ref.nu, got.nu, equal_nan=True)),
                                          verified=bool(np.array_equal(ref.verified, got.verified)),
                                          recomputed=[ref.info["recomputed_points"], got.info["recomputed_points"]])
    dm = jaxctcr.dominant_map(rig, np.linspace(0, 0.18, 21), np.linspace(0, 0.17, 19), mode="certified", mesh=mesh)
    dm0 = jaxctcr.dominant_map(rig, np.linspace(0, 0.18, 21), np.linspace(0, 0.17, 19), mode="certified")
    out["dominant_map"] = dict(diff=float(np.nanmax(np.abs(dm.rightmost - dm0.rightmost))),
                               devices=dm.settings["devices"])
    print("RESULT " + json.dumps(out))
""")


@pytest.mark.slow                   # a subprocess compiling the sharded kernels (~27 s); `make test` runs it
def test_mesh_gives_the_same_result_as_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               OPENBLAS_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    out = json.loads(line[len("RESULT "):])
    for key, r in out.items():
        if key == "dominant_map":
            assert r["diff"] < 1e-12 and r["devices"] == 4
            continue
        assert r["devices"] == 4, key
        assert r["same_nan"] and r["diff"] < 1e-12, (key, r)
        assert r["nu"] and r["verified"], (key, r)
        assert r["recomputed"][0] == r["recomputed"][1], (key, r)
