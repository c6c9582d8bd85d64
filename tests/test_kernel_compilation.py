"""Kernel declaration, the caches' keys, and the ahead-of-time build against numba's JIT."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from blends import kernels

SRC = Path(kernels.__file__).parent
HERE = Path(__file__).parent

# Runs every entry kernel on a small flight and saves what they return (both state sizes).
SCENARIO = r"""
import sys
import numpy as np
sys.path.insert(0, sys.argv[2])
from twin_scenario import noisy_chain
from blends import kernels
from blends.data.sensors import gauss_markov
from blends.evaluation.trajectory_io import _format_rows
from blends.navigation import smoothers
from blends.navigation.mechanization import chain_midpoints, integrate
out = {}
for state in ("off", "gauss_markov"):
    fwd, bwd = noisy_chain(6.0, 3, ((3.0, 4.0),), state)
    tfs, rtss = smoothers.tfs(fwd.records, bwd), smoothers.rtss(fwd.records)
    out |= {f"{state}_{k}": v for k, v in (("x_post", fwd.records.x_post),
            ("P_post", fwd.records.P_post), ("b_P", bwd.P_prior), ("tfs_x", tfs.x),
            ("tfs_P", tfs.P), ("rtss_x", rtss.x), ("rtss_P", rtss.P))}
rng = np.random.default_rng(0)
x0 = fwd.records.x_post[0, :16].copy()
out["integrate"] = integrate(x0, np.arange(50) * 0.005, rng.normal(0, 0.1, (50, 3)),
                             rng.normal(0, 1.0, (50, 3)) + [0.0, 0.0, -9.8])
q = rng.normal(size=(20, 4))
out["midpoints"] = chain_midpoints(q / np.linalg.norm(q, axis=1, keepdims=True))
out["gm"] = gauss_markov(np.arange(100) * 0.1, 1.0, 5.0, np.random.default_rng(1))
from blends.navigation.fix_jumps import fix_steps
step, step_var, chi = fix_steps(np.arange(60) * 0.2, rng.normal(size=(60, 3)))
out |= {"fix_step": step, "fix_step_var": step_var, "fix_chi": chi}
out["csv"] = np.frombuffer(_format_rows(np.arange(5) * 0.1, rng.normal(size=(5, 15))), np.uint8)
# the BLENDS fusion as training and inference call it: broadcast (read-only) inputs
from blends.learning.fusion import blends_fusion, information_from_covariance
P = fwd.records.P_post[:, :15, :15]
info = information_from_covariance(P)
zeros = np.zeros((P.shape[0], 15))
dx_s, P_s = blends_fusion(zeros + 0.1, info, zeros, info[::-1], zeros, np.full(15, 0.1), zeros,
                          np.ones(15), np.zeros(15))
out |= {"fusion_info": info, "fusion_dx": dx_s, "fusion_P": P_s}
# numba is imported only where the JIT served a call
out["numba_imported"] = np.array("numba" in sys.modules)
np.savez(sys.argv[1], **out)
"""


def _run_scenario(tmp_path, mode: str) -> dict:
    out = tmp_path / f"{mode}.npz"
    env = dict(os.environ, BLENDS_KERNELS=mode)
    subprocess.run([sys.executable, "-c", SCENARIO, str(out), str(HERE / "navigation")],
                   check=True, env=env, timeout=900)
    return dict(np.load(out))


def test_ahead_of_time_kernels_equal_the_jit_bit_for_bit(tmp_path):
    aot, jit = _run_scenario(tmp_path, "aot"), _run_scenario(tmp_path, "jit")
    assert not aot.pop("numba_imported")  # every entry kernel came from the AOT module
    assert jit.pop("numba_imported")
    assert aot.keys() == jit.keys()
    for key, value in jit.items():
        np.testing.assert_array_equal(aot[key], value, err_msg=key)


def test_every_module_with_kernels_is_in_the_cache_key():
    declared = {m.split(".", 1)[1].replace(".", "/") + ".py" for m in kernels.KERNEL_MODULES}
    found = {str(p.relative_to(SRC)) for p in SRC.rglob("*.py")
             if "@kernel" in p.read_text() and p.name != "kernels.py"}
    assert found <= declared
    assert not [m for m in ("njit", "from numba") if any(
        m in p.read_text() for p in SRC.rglob("*.py") if p.name != "kernels.py")]


def test_cache_folders_follow_the_sources_and_the_home(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert kernels.jit_cache_dir() == tmp_path / "blends" / "numba" / kernels.source_digest()
    assert kernels.aot_dir().parent == tmp_path / "blends" / "aot"
    digest = kernels.source_digest()
    sources = kernels._source_files()
    monkeypatch.setattr(kernels, "_source_files", lambda: [*sources, tmp_path / "x.py"])
    (tmp_path / "x.py").write_text("one")
    first = kernels.source_digest()
    (tmp_path / "x.py").write_text("two")
    assert len({digest, first, kernels.source_digest()}) == 3


def test_signature_notation_reads_as_numba_types():
    sig = kernels.Signature("f8:1, i8, b1:1, u1:2r, i8*15 -> (f8:3, i8)")
    assert sig.numba == ("Tuple((float64[:, :, ::1], int64,))(float64[::1], int64, bool[::1], "
                         "Array(uint8, 2, 'C', True), UniTuple(int64, 15))")
    for bad in ("f8:1", "f4:1 -> f8", "f8:x -> f8", "i8*y -> f8"):
        with pytest.raises(ValueError):
            kernels.Signature(bad)


def test_only_the_declared_types_go_to_the_ahead_of_time_module():
    """pycc's functions check nothing (a float32 array where float64 is declared crashes
    the process), so every call is checked first."""
    sig = kernels.Signature("f8:2, i8, f8, u1:1r, i8*3 -> i8")
    a = np.zeros((4, 3))
    ro = np.zeros(5, np.uint8)
    ro.flags.writeable = False
    assert sig.matches((a, 3, 2, ro, (1, 2, 3)))
    assert sig.matches((a, np.int64(3), 2.5, np.zeros(5, np.uint8), (1, 2, 3)))
    for bad in ((a.astype(np.float32), 3, 2.0, ro, (1, 2, 3)),  # dtype
                (a[:, ::2], 3, 2.0, ro, (1, 2, 3)),  # not C-contiguous
                (np.asfortranarray(a), 3, 2.0, ro, (1, 2, 3)),
                (a[0], 3, 2.0, ro, (1, 2, 3)),  # ndim
                (a, 3.0, 2.0, ro, (1, 2, 3)),  # a float for an int
                (a, 3, True, ro, (1, 2, 3)),  # a bool for a float
                (a, 3, 2.0, ro, (1, 2)),  # tuple length
                (a, 3, 2.0, ro),  # argument count
                ):
        assert not sig.matches(bad)
    frozen = a.copy()
    frozen.flags.writeable = False  # a kernel may write into a non-read-only argument
    assert not sig.matches((frozen, 3, 2.0, ro, (1, 2, 3)))


_FALLBACK = r"""
import sys
import numpy as np
from blends import kernels
from blends.navigation.mechanization import integrate
x0 = np.zeros(16); x0[0] = 0.8; x0[6] = 1.0
t = np.arange(20) * 0.005
gyro = np.full((20, 3), 0.01); accel = np.tile([0.1, 0.0, -9.8], (20, 1))
ref = integrate(x0, t, gyro, accel)
print(kernels._aot_state.get("module") is not None, "numba" in sys.modules)
low = integrate(x0, t, gyro.astype(np.float32), accel[:, :])  # float32: the JIT
np.testing.assert_allclose(low, ref, rtol=0, atol=1e-6)
print("numba" in sys.modules)
"""


def _fallback_run(tmp_path, mode, failed: bool):
    """The scenario above with a cache of its own, optionally holding a failed build."""
    cache = tmp_path / "cache"
    env = dict(os.environ, BLENDS_KERNELS=mode, XDG_CACHE_HOME=str(cache),
               NUMBA_CACHE_DIR=str(kernels.jit_cache_dir()))  # the JIT cache stays warm
    folder = cache / "blends" / "aot" / kernels.aot_key()
    folder.mkdir(parents=True, exist_ok=True)
    if failed:
        (folder / "FAILED").write_text("gcc: not found")
    else:  # the real module, copied
        built = kernels._find_extension(kernels.aot_dir()) or pytest.skip("no AOT build")
        (folder / built.name).write_bytes(built.read_bytes())
    return subprocess.run([sys.executable, "-c", _FALLBACK], capture_output=True, text=True,
                          env=env, timeout=600)


def test_a_call_of_other_types_goes_to_the_jit(tmp_path):
    kernels.aot_module()  # built in the user's cache if it was not
    res = _fallback_run(tmp_path, "auto", failed=False)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["True", "False", "True"]


def test_a_failed_build_is_not_retried_and_the_jit_serves(tmp_path):
    res = _fallback_run(tmp_path, "auto", failed=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["False", "True", "True"]
    assert "compiling" not in res.stderr
    strict = _fallback_run(tmp_path, "aot", failed=True)
    assert strict.returncode != 0
    assert "KernelBuildError" in strict.stderr and "gcc: not found" in strict.stderr
