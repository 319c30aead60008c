"""The loop's small dense algebra (diffdrive.estimation.loop) against numpy's LAPACK, for the
written-out sizes (n ≤ 3) and the general loops (n = 4 … 7)."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.estimation import loop as L


def _spd(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    return A @ A.T + 0.1 * np.eye(n)


def _pad(M: np.ndarray) -> np.ndarray:
    out = np.zeros((16, 16))
    out[: M.shape[0], : M.shape[1]] = M
    return out


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cholesky_inverse_and_nees_match_lapack(n, seed):
    S = _spd(n, seed)
    Lm, out, tmp, tmp2 = (np.zeros((16, 16)) for _ in range(4))
    assert L.cholesky(_pad(S), n, Lm)
    np.testing.assert_allclose(Lm[:n, :n], np.linalg.cholesky(S), rtol=0, atol=1e-12)
    assert np.all(np.triu(Lm[:n, :n], 1) == 0.0)
    L.inverse_from_cholesky(Lm, n, out, tmp)
    np.testing.assert_allclose(out[:n, :n], np.linalg.inv(S), rtol=1e-11, atol=1e-12)
    e = np.zeros(16)
    e[:n] = np.random.default_rng(seed + 10).normal(size=n)
    nees = L.nees(e, _pad(S), n, Lm, tmp)
    assert nees == pytest.approx(float(e[:n] @ np.linalg.solve(S, e[:n])), rel=1e-11)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_not_positive_definite_is_refused_then_repaired(n):
    S = _spd(n, 3)
    w, V = np.linalg.eigh(S)
    w[0] = -0.5  # one negative eigenvalue
    A = _pad(V @ np.diag(w) @ V.T)
    Lm = np.zeros((16, 16))
    assert not L.cholesky(A, n, Lm)
    assert L.repair(A, n, Lm) == 1
    repaired = A[:n, :n]
    assert np.linalg.eigvalsh(repaired).min() > 0.0
    # only the negative direction moved: the others keep their eigenvalues
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(repaired))[1:], np.sort(w)[1:],
                               rtol=1e-9)
    assert L.repair(_pad(np.full((n, n), np.nan)), n, Lm) == -1


def test_kernels_are_callable_from_python():
    """Every layer's kernels are plain numba functions that Python may call too (a kernel
    compiled without its CPython wrapper would crash the interpreter instead)."""
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from diffdrive.models import kernels as M\n"
            "from diffdrive.control import kernels as C\n"
            "from diffdrive.estimation import loop as L\n"
            "from diffdrive.sensors import kernels as S\n"
            "print(M.arc_step(0.0, 0.0, 0.0, 1.0, 0.0, 0.1)[0])\n"
            "print(C.shunting_step(0.0, 1.0, 5.0, 3.0, 3.0, 0.1))\n"
            "print(L.cholesky(np.eye(16), 3, np.zeros((16, 16))))\n"
            "print(S.normal_cdf(0.0))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-500:]
    lines = r.stdout.split()
    assert float(lines[0]) == pytest.approx(0.1) and lines[2] == "True"
    assert float(lines[3]) == 0.5
