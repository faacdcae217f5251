"""The hand-written C numerics (vigen/backends/c/numerics.c) on their own.

A C harness written here includes numerics.c, compiles under the strict flags (and once
more under the sanitizers), reads cases from stdin and prints its numbers with
``%.17g``: the sparse solve against numpy and :func:`vigen.factor.solve` on random sparse
SPD and non-symmetric matrices factored by :func:`vigen.factor.sparse_factor`, the sparse
factor against :func:`vigen.sparse.factor_numbers` bit for bit (and its refusals), Newton
on small nonlinear systems (converged, the cap, a non-finite residual, a singular
Jacobian; its linear solve is the sparse factor on a full pattern), the batch driver against a Python loop, and
every section pasted alone (with what it needs) compiling warning-free.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from vigen.backends.c.files import NUMERICS, numerics_sections, numerics_source
from vigen.factor import Pattern, SparseFactor, pattern_for, sparse_factor
from vigen.factor import solve as factor_solve
from vigen.sparse import FactorError, factor_numbers

GCC = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("gcc") or "gcc"
STRICT = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]
SANITIZE = ["-std=c99", "-g", "-O1", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
            "-fno-omit-frame-pointer"]
VG_OK, VG_NONFINITE, VG_NOT_CONVERGED, VG_BAD_ARGUMENT, VG_SINGULAR = 0, 1, 2, 3, 4

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "numerics.c"

static double *read_doubles(long count) {
    double *x = (double *)malloc((size_t)(count > 0 ? count : 1) * sizeof(double));
    long k;
    if (x == NULL) {
        exit(90);
    }
    for (k = 0; k < count; ++k) {
        if (scanf("%lf", &x[k]) != 1) {
            exit(91);
        }
    }
    return x;
}

/* count doubles of garbage (the factor's work vectors take any contents). */
static double *work_doubles(long count) {
    double *x = (double *)malloc((size_t)(count > 0 ? count : 1) * sizeof(double));
    long k;
    if (x == NULL) {
        exit(90);
    }
    for (k = 0; k < count; ++k) {
        x[k] = (double)(k % 7) - 3.5;
    }
    return x;
}

static int *read_ints(long count) {
    int *x = (int *)malloc((size_t)(count > 0 ? count : 1) * sizeof(int));
    long k;
    if (x == NULL) {
        exit(90);
    }
    for (k = 0; k < count; ++k) {
        if (scanf("%d", &x[k]) != 1) {
            exit(92);
        }
    }
    return x;
}

static long read_long(void) {
    long v;
    if (scanf("%ld", &v) != 1) {
        exit(93);
    }
    return v;
}

static void print_doubles(const double *x, long count) {
    long k;
    for (k = 0; k < count; ++k) {
        printf(" %.17g", x[k]);
    }
}

/* Newton test systems, mode 0: F_i = x_i^3 + x_i + eps (sum_j x_j)^2 - b_i;
 * mode 1: F_i = log(x_i) - b_i; mode 2: F_i = x_i^2 - b_i. */
struct sys {
    int mode;
    long n;
    const double *b;
    double eps;
};

static void sys_residual(const void *ctx, const double *x, double *g) {
    const struct sys *s = (const struct sys *)ctx;
    double sum = 0.0;
    long i;
    for (i = 0; i < s->n; ++i) {
        sum += x[i];
    }
    for (i = 0; i < s->n; ++i) {
        if (s->mode == 0) {
            g[i] = x[i] * x[i] * x[i] + x[i] + s->eps * sum * sum - s->b[i];
        } else if (s->mode == 1) {
            g[i] = log(x[i]) - s->b[i];
        } else {
            g[i] = x[i] * x[i] - s->b[i];
        }
    }
}

static void sys_jacobian(const struct sys *s, const double *x, double *jac) {
    double sum = 0.0;
    long i, j;
    for (i = 0; i < s->n; ++i) {
        sum += x[i];
    }
    for (i = 0; i < s->n; ++i) {
        for (j = 0; j < s->n; ++j) {
            double v = 0.0;
            if (s->mode == 0) {
                v = 2.0 * s->eps * sum + (i == j ? 3.0 * x[i] * x[i] + 1.0 : 0.0);
            } else if (i == j) {
                v = s->mode == 1 ? 1.0 / x[i] : 2.0 * x[i];
            }
            jac[i * s->n + j] = v;
        }
    }
}

/* g <- J^{-1} g with the sparse factor on the full pattern (row k: columns 0 .. k-1). */
#define SYS_MAX 16
static int sys_solve(const void *ctx, const double *x, double *g) {
    const struct sys *s = (const struct sys *)ctx;
    const long n = s->n;
    double jac[SYS_MAX * SYS_MAX], diag[SYS_MAX], lower[SYS_MAX * SYS_MAX], upper[SYS_MAX * SYS_MAX];
    double inv[SYS_MAX], xr[SYS_MAX], xc[SYS_MAX], scale[SYS_MAX];
    int ptr[SYS_MAX + 1], cols[SYS_MAX * SYS_MAX];
    long k, j, p = 0, row;
    if (n > SYS_MAX) {
        exit(96);
    }
    sys_jacobian(s, x, jac);
    for (k = 0; k < n; ++k) {
        ptr[k] = (int)p;
        diag[k] = jac[k * n + k];
        for (j = 0; j < k; ++j) {
            cols[p] = (int)j;
            lower[p] = jac[k * n + j];
            upper[p] = jac[j * n + k];
            ++p;
        }
    }
    ptr[n] = (int)p;
    if (vg_sparse_factor(n, ptr, cols, diag, lower, upper, inv, xr, xc, scale, &row) != VG_OK) {
        return VG_SINGULAR;
    }
    vg_sparse_solve(n, 1, 0, ptr, cols, lower, upper, inv, g);  /* width 1, identity: off = cols */
    return VG_OK;
}

/* Batch driver test: two values per state, a harmonic oscillator in leapfrog form that
 * reports VG_NONFINITE once |q| exceeds LIMIT. */
#define TOY_N 2
#define TOY_H 0.125
#define LIMIT 1000.0

static int toy_check(const double *q) {
    long k;
    for (k = 0; k < TOY_N; ++k) {
        if (!(fabs(q[k]) <= LIMIT)) {
            return VG_NONFINITE;
        }
    }
    return VG_OK;
}

static int toy_start(const void *ctx, const double *q0, const double *v0, double *q1) {
    long k;
    (void)ctx;
    for (k = 0; k < TOY_N; ++k) {
        q1[k] = q0[k] + TOY_H * v0[k];
    }
    return toy_check(q1);
}

static int toy_step(const void *ctx, const double *q_prev, const double *q, double *q_next) {
    long k;
    (void)ctx;
    for (k = 0; k < TOY_N; ++k) {
        q_next[k] = 2.0 * q[k] - q_prev[k] - TOY_H * TOY_H * q[k];
    }
    return toy_check(q_next);
}

int main(void) {
    char cmd[16];
    while (scanf("%15s", cmd) == 1) {
        if (cmd[0] == 's') {            /* solve size width has_perm has_ptr nnz perm ptr cols l u inv x */
            const long size = read_long(), width = read_long(), has_perm = read_long();
            const long has_ptr = read_long(), nnz = read_long();
            int *perm = read_ints(has_perm ? size : 0);
            int *ptr = read_ints(has_ptr ? size + 1 : 0);
            int *cols = read_ints(has_ptr ? nnz : 0);
            double *l = read_doubles(has_ptr ? nnz : 0), *u = read_doubles(has_ptr ? nnz : 0);
            double *inv_diag = read_doubles(size), *x = read_doubles(size * width);
            int *roff = malloc(sizeof(int) * (size_t)(size > 0 ? size : 1));
            int *off = malloc(sizeof(int) * (size_t)(has_ptr && nnz > 0 ? nnz : 1));
            long q;
            for (q = 0; q < size; ++q) {
                roff[q] = (int)((has_perm ? perm[q] : q) * width);
            }
            for (q = 0; has_ptr && q < nnz; ++q) {
                off[q] = (int)((has_perm ? perm[cols[q]] : cols[q]) * width);
            }
            vg_sparse_solve(size, width, has_perm ? roff : 0, has_ptr ? ptr : 0, has_ptr ? off : 0,
                            has_ptr ? l : 0, has_ptr ? u : 0, inv_diag, x);
            free(roff); free(off);
            printf("solve");
            print_doubles(x, size * width);
            free(perm); free(ptr); free(cols); free(l); free(u); free(inv_diag); free(x);
        } else if (cmd[0] == 'f') {     /* factor size nnz ptr cols diag lower upper */
            const long size = read_long(), nnz = read_long();
            int *ptr = read_ints(size + 1), *cols = read_ints(nnz);
            double *diag = read_doubles(size), *lower = read_doubles(nnz), *upper = read_doubles(nnz);
            double *inv = work_doubles(size), *xr = work_doubles(size), *xc = work_doubles(size);
            double *scale = work_doubles(size);
            long row = 7;
            int status;
            status = vg_sparse_factor(size, ptr, cols, diag, lower, upper, inv, xr, xc, scale, &row);
            printf("factor %d %ld", status, row);
            if (status == VG_OK) {
                print_doubles(diag, size);
                print_doubles(lower, nnz);
                print_doubles(upper, nnz);
                print_doubles(inv, size);
            }
            free(ptr); free(cols); free(diag); free(lower); free(upper); free(inv); free(xr); free(xc);
            free(scale);
        } else if (cmd[0] == 'n') {     /* newton mode n tolerance max_iterations scale eps b x */
            struct sys s;
            vg_newton_problem pb;
            double *head, *b, *x, *g, residual;
            long iterations;
            int status;
            s.mode = (int)read_long();
            s.n = read_long();
            pb.n = s.n;
            pb.residual = sys_residual;
            pb.solve = sys_solve;
            if (scanf("%lf %ld", &pb.tolerance, &pb.max_iterations) != 2) {
                return 95;
            }
            head = read_doubles(2);         /* scale, eps */
            b = read_doubles(s.n);
            x = read_doubles(s.n);
            s.b = b;
            s.eps = head[1];
            g = (double *)malloc((size_t)s.n * sizeof(double));
            if (g == NULL) {
                return 90;
            }
            status = vg_newton(&pb, &s, head[0], x, g, &iterations, &residual);
            printf("newton %d %ld %.17g", status, iterations, residual);
            print_doubles(x, s.n);
            free(head); free(b); free(x); free(g);
        } else if (cmd[0] == 'v') {     /* vec count x */
            const long count = read_long();
            double *x = read_doubles(count);
            printf("vec %.17g %d", vg_max_abs(x, count), vg_finite(x, count));
            free(x);
        } else if (cmd[0] == 'b') {     /* batch count steps q0s v0s */
            const long count = read_long(), steps = read_long();
            const long runs = count > 0 ? count : 0;
            double *q0s = read_doubles(runs * TOY_N), *v0s = read_doubles(runs * TOY_N);
            double *q_final = read_doubles(runs * TOY_N), work[2 * TOY_N];
            long failed_index = 7, failed_step = 7;
            int status = vg_simulate_batch(TOY_N, toy_start, toy_step, 0, count, q0s, v0s, steps, q_final, work,
                                           &failed_index, &failed_step);
            printf("batch %d %ld %ld", status, failed_index, failed_step);
            print_doubles(q_final, runs * TOY_N);
            free(q0s); free(v0s); free(q_final);
        } else {
            return 94;
        }
        printf("\n");
    }
    return 0;
}
"""


def _compile(tmp: Path, source: str, name: str, flags: Sequence[str]) -> Path:
    path = tmp / f"{name}.c"
    path.write_text(source, encoding="utf-8")
    exe = tmp / name
    proc = subprocess.run([GCC, *flags, f"-I{NUMERICS.parent}", str(path), "-o", str(exe), "-lm"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    return exe


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("numerics")
    return (_compile(tmp, HARNESS, "strict", [*STRICT, "-O2"]),
            _compile(tmp, HARNESS, "sanitized", SANITIZE))


def _tokens(values: Sequence[float | int]) -> str:
    return " ".join(repr(float(v)) if isinstance(v, float) else str(int(v)) for v in values)


def run(harness: tuple[Path, Path], cases: Sequence[str]) -> list[list[str]]:
    """Run ``cases`` through both builds (the outputs must agree); one token list per case."""
    text = "\n".join(cases) + "\n"
    outs = []
    for exe in harness:
        proc = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=False, timeout=120)
        assert proc.returncode == 0 and proc.stderr == "", (exe.name, proc.returncode, proc.stderr)
        outs.append(proc.stdout)
    assert outs[0] == outs[1]
    lines = [line.split() for line in outs[0].splitlines()]
    assert len(lines) == len(cases)
    return lines


# ------------------------------------------------------------ sparse solve and factor


def _spd_sparse(rng: np.random.Generator, size: int, extra: int) -> np.ndarray:
    """A random symmetric positive definite matrix: a ring plus ``extra`` random chords,
    diagonally dominant."""
    a = np.zeros((size, size))
    pairs = [(k, (k + 1) % size) for k in range(size) if size > 2] + [
        tuple(rng.choice(size, 2, replace=False)) for _ in range(extra if size > 1 else 0)]
    for r, c in pairs:
        if r != c:
            a[r, c] = a[c, r] = rng.uniform(-1.0, 1.0)
    a += np.diag(np.abs(a).sum(axis=1) + rng.uniform(0.5, 2.0, size))
    return a


def _nonsymmetric(rng: np.random.Generator, size: int, extra: int) -> np.ndarray:
    """A diagonally dominant non-symmetric matrix on a non-symmetric pattern."""
    a = np.zeros((size, size))
    for _ in range(size + extra):
        r, c = rng.integers(0, size, 2)
        if r != c:
            a[r, c] = rng.uniform(-2.0, 2.0)
    a += np.diag(np.abs(a).sum(axis=1) * rng.uniform(1.1, 2.0, size) + rng.uniform(0.1, 1.0, size))
    return a


def _entries(a: np.ndarray) -> dict[tuple[int, int], float]:
    return {(int(r), int(c)): float(a[r, c]) for r, c in zip(*np.nonzero(a), strict=True)}


def _solve_case(f: SparseFactor, width: int, x: np.ndarray, pass_perm: bool) -> str:
    has_ptr = len(f.l) > 0
    head = [f.size, width, int(pass_perm), int(has_ptr), len(f.l) if has_ptr else 0]
    body = (list(f.perm) if pass_perm else []) + (list(f.ptr) + list(f.cols) if has_ptr else [])
    nums = (list(f.l) + list(f.u) if has_ptr else []) + list(f.inv_diag) + list(x.ravel())
    return "solve " + _tokens(head + body) + " " + _tokens([float(v) for v in nums])


SOLVE_CASES = [  # (size, extra chords, shuffled)
    (1, 0, False), (6, 0, False), (2, 0, False), (9, 2, False), (12, 5, True), (25, 10, True), (40, 30, True),
]


def _matrices(rng: np.random.Generator) -> list[np.ndarray]:
    out = []
    for size, extra, shuffled in SOLVE_CASES:
        b = _spd_sparse(rng, size, extra) if size != 6 else np.diag(rng.uniform(0.5, 2.0, size))
        if shuffled:
            p = rng.permutation(size)
            b = b[np.ix_(p, p)]
        out.append(b)
        if size > 2:
            out.append(_nonsymmetric(rng, size, extra))
    return out


@pytest.mark.parametrize("width", [1, 3])
def test_sparse_solve_against_numpy(harness: tuple[Path, Path], width: int) -> None:
    rng = np.random.default_rng(11 + width)
    cases, expect = [], []
    saw_perm = saw_diagonal = False
    for b in _matrices(rng):
        size = b.shape[0]
        f = sparse_factor(size, _entries(b))
        identity = f.perm == tuple(range(size))
        saw_perm |= not identity
        saw_diagonal |= len(f.l) == 0
        x = rng.normal(size=(size, width))
        # B = B_s (x) I_width: the same factor solves every coordinate of a row.
        want = np.linalg.solve(np.kron(b, np.eye(width)), x.ravel()).reshape(size, width)
        python = np.array(factor_solve(f, x.tolist()))
        for pass_perm in ([True, False] if identity else [True]):
            cases.append(_solve_case(f, width, x, pass_perm))
            expect.append((want, python, np.linalg.cond(b)))
    assert saw_perm and saw_diagonal
    for out, (want, python, cond) in zip(run(harness, cases), expect, strict=True):
        assert out[0] == "solve"
        got = np.array([float(t) for t in out[1:]]).reshape(want.shape)
        assert np.max(np.abs(got - want)) <= 1e-13 * cond * (1.0 + np.max(np.abs(want)))
        # The same substitution in the same order as the Python backend: the same bits.
        assert np.array_equal(got, python)


def _scatter(f_pattern: Pattern, b: np.ndarray) -> tuple[list[float], list[float], list[float]]:
    size, nnz = f_pattern.size, f_pattern.nnz
    a = [0.0] * (size + 2 * nnz)
    for rc, v in _entries(b).items():
        a[f_pattern.slots()[rc]] += v
    return a[:size], a[size:size + nnz], a[size + nnz:]


def _factor_case(pattern: Pattern, diag: list[float], lower: list[float], upper: list[float]) -> str:
    return (f"factor {pattern.size} {pattern.nnz} " + _tokens(list(pattern.ptr) + list(pattern.cols)) + " "
            + _tokens([float(v) for v in [*diag, *lower, *upper]]))


def test_sparse_factor_is_factor_numbers_bit_for_bit(harness: tuple[Path, Path]) -> None:
    rng = np.random.default_rng(21)
    cases, expect = [], []
    for b in _matrices(rng) + _matrices(rng):
        size = b.shape[0]
        pattern = pattern_for(size, _entries(b))
        diag, lower, upper = _scatter(pattern, b)
        cases.append(_factor_case(pattern, diag, lower, upper))
        d, lo, up = list(diag), list(lower), list(upper)
        inv = factor_numbers(size, pattern.ptr, pattern.cols, d, lo, up)
        expect.append((pattern, b, [*d, *lo, *up, *inv]))
    for out, (pattern, b, want) in zip(run(harness, cases), expect, strict=True):
        assert out[:3] == ["factor", str(VG_OK), "-1"], out[:3]
        got = [float(t) for t in out[3:]]
        assert got == want  # the same loops in the same order: the same bits
        size, nnz = pattern.size, pattern.nnz
        f = SparseFactor(pattern, tuple(got[size:size + nnz]), tuple(got[size + nnz:size + 2 * nnz]),
                         tuple(got[size + 2 * nnz:]))
        x = rng.normal(size=(size, 1))
        assert np.allclose(np.array(factor_solve(f, x.tolist())), np.linalg.solve(b, x), rtol=1e-10, atol=1e-12)


def test_sparse_factor_refuses_what_factor_numbers_refuses(harness: tuple[Path, Path]) -> None:
    rng = np.random.default_rng(22)
    b = _spd_sparse(rng, 8, 4)
    pattern = pattern_for(8, _entries(b))
    diag, lower, upper = _scatter(pattern, b)
    bads = []
    for k in (0, 3, 7):            # a zero pivot in the permuted row k
        d = list(diag)
        d[k] = 0.0
        bads.append((d, lower, upper))
    tiny = list(diag)
    tiny[0] = 1e-13 * max(abs(v) for v in [*diag, *lower, *upper])  # below PIVOT_RATIO of its row
    bads.append((tiny, lower, upper))
    nan = list(lower)
    nan[0] = np.nan
    bads.append((diag, nan, upper))
    inf = list(upper)
    inf[-1] = np.inf
    bads.append((diag, lower, inf))
    sub = [5e-324] + list(diag[1:])   # a subnormal pivot: its reciprocal is not finite
    bads.append((sub, [0.0] * len(lower), [0.0] * len(upper)))
    huge = list(diag)
    huge[1] = np.inf
    bads.append((huge, lower, upper))
    cases = [_factor_case(pattern, d, lo, up) for d, lo, up in bads]
    refused = 0
    for out, (d, lo, up) in zip(run(harness, cases), bads, strict=True):
        try:
            d, lo, up = list(d), list(lo), list(up)
            inv = factor_numbers(8, pattern.ptr, pattern.cols, d, lo, up)
        except FactorError as exc:
            refused += 1
            assert out == ["factor", str(VG_SINGULAR), str(exc.row)], (out, exc.row)
        else:  # a zero entry of A that elimination fills in: the same numbers
            assert out[:3] == ["factor", str(VG_OK), "-1"]
            assert [float(t) for t in out[3:]] == [*d, *lo, *up, *inv]
    assert refused >= 6


# --------------------------------------------------------------------------- Newton


def _newton_case(mode: int, b: Sequence[float] | np.ndarray, x0: Sequence[float] | np.ndarray, tol: float = 1e-12,
                 maxit: int = 50, scale: float = 1.0, eps: float = 0.0) -> str:
    return (f"newton {mode} {len(b)} {tol!r} {maxit} {scale!r} {eps!r} "
            + _tokens([float(v) for v in b] + [float(v) for v in x0]))


def _residual(mode: int, b: np.ndarray, x: np.ndarray, eps: float) -> np.ndarray:
    if mode == 0:
        return x ** 3 + x + eps * np.sum(x) ** 2 - b
    if mode == 1:
        return np.log(x) - b
    return x * x - b


def _parse_newton(out: list[str]) -> tuple[int, int, float, np.ndarray]:
    assert out[0] == "newton"
    return int(out[1]), int(out[2]), float(out[3]), np.array([float(t) for t in out[4:]])


def test_newton_converges(harness: tuple[Path, Path]) -> None:
    from vigen.backends.python import numerics as py_numerics

    rng = np.random.default_rng(9)
    systems = []
    for n in (1, 2, 4, 7):
        b = rng.uniform(-5.0, 5.0, n)
        systems.append((0, b, np.zeros(n), 0.1))
        systems.append((0, b, np.full(n, 3.0), 0.05))
    systems.append((1, np.array([0.5, -0.5, 1.0]), np.array([1.0, 1.0, 1.0]), 0.0))
    systems.append((2, np.array([2.0, 9.0]), np.array([1.0, 1.0]), 0.0))
    cases = [_newton_case(mode, b, x0, eps=eps, scale=1.0 + float(np.max(np.abs(b)))) for mode, b, x0, eps in systems]
    for out, (mode, b, x0, eps) in zip(run(harness, cases), systems, strict=True):
        status, iterations, residual, x = _parse_newton(out)
        assert status == VG_OK and 1 <= iterations < 50, out
        assert np.max(np.abs(_residual(mode, b, x, eps))) <= 1e-10 * (1.0 + np.max(np.abs(b)))
        assert residual == residual and residual >= 0.0
        # The Python backend's Newton (same rule, a LAPACK solve here) finds the same root.

        def jac(y: np.ndarray, mode: int = mode, eps: float = eps) -> np.ndarray:
            if mode == 0:
                return np.diag(3.0 * y ** 2 + 1.0) + 2.0 * eps * np.sum(y)
            return np.diag(1.0 / y if mode == 1 else 2.0 * y)

        def linear(y: np.ndarray, g: np.ndarray, jac: object = jac) -> np.ndarray:
            return np.linalg.solve(jac(y), g)  # type: ignore[operator]

        want = py_numerics.newton(lambda y, mode=mode, b=b, eps=eps: _residual(mode, b, y, eps), linear, x0.copy(),
                                  1e-12, 50, 1.0 + float(np.max(np.abs(b))), "test", 0)
        assert np.allclose(x, want, rtol=1e-12, atol=1e-12)


def test_newton_exact_guess_takes_one_residual(harness: tuple[Path, Path]) -> None:
    x_star = [0.5, -1.25, 2.0]
    total = 0.0
    for v in x_star:
        total += v
    b = [v * v * v + v + 0.1 * total * total for v in x_star]  # the harness's float operations: F(x*) = 0
    (out,) = run(harness, [_newton_case(0, b, x_star, eps=0.1)])
    status, iterations, residual, x = _parse_newton(out)
    assert (status, iterations, residual) == (VG_OK, 1, 0.0)
    assert np.array_equal(x, x_star)


def test_newton_reports_the_cap(harness: tuple[Path, Path]) -> None:
    b = np.array([100.0, -50.0, 7.0])
    cases = [_newton_case(0, b, np.full(3, 40.0), maxit=cap, eps=0.01) for cap in (1, 2, 3)]
    cases.append(_newton_case(0, b, np.full(3, 40.0), maxit=0))
    cases.append(_newton_case(0, b, np.full(3, 40.0), tol=1e-15, maxit=200, eps=0.01))
    outs = run(harness, cases)
    last = np.inf
    for cap, out in zip((1, 2, 3), outs, strict=False):
        status, iterations, residual, x = _parse_newton(out)
        assert (status, iterations) == (VG_NOT_CONVERGED, cap)
        assert np.isfinite(residual) and residual < last and np.all(np.isfinite(x))
        last = residual
    status, iterations, residual, x = _parse_newton(outs[3])
    assert (status, iterations, residual) == (VG_NOT_CONVERGED, 0, np.inf)
    assert np.array_equal(x, np.full(3, 40.0))
    status, iterations, _, _ = _parse_newton(outs[4])
    assert status == VG_OK and iterations < 200


def test_newton_nonfinite_residual_and_singular_jacobian(harness: tuple[Path, Path]) -> None:
    cases = [
        # log: the first update overshoots to x < 0, so the second residual is NaN.
        _newton_case(1, [0.0], [10.0]),
        # A NaN or infinite guess: the first residual is not finite.
        _newton_case(0, [1.0, 2.0], [np.nan, 0.0]),
        _newton_case(0, [1.0, 2.0], [0.0, np.inf]),
        # x^2 - 2 from x = 0: the Jacobian 2x is singular.
        _newton_case(2, [2.0], [0.0]),
    ]
    outs = run(harness, cases)
    status, iterations, residual, x = _parse_newton(outs[0])
    assert (status, iterations) == (VG_NONFINITE, 2) and np.isnan(residual)
    assert x[0] == pytest.approx(10.0 * (1.0 - np.log(10.0)))
    for out in outs[1:3]:
        status, iterations, residual, _ = _parse_newton(out)
        assert (status, iterations) == (VG_NONFINITE, 1) and not np.isfinite(residual)
    status, iterations, residual, x = _parse_newton(outs[3])
    assert (status, iterations, residual) == (VG_SINGULAR, 1, 2.0)
    assert x[0] == 0.0


# ---------------------------------------------------------- max_abs and finite


def test_max_abs_and_finite(harness: tuple[Path, Path]) -> None:
    vectors = [[], [0.0], [-3.0, 2.0], [1.0, -np.inf, 2.0], [np.nan, 5.0], [5.0, np.nan, -7.0], [-0.0, 1e308]]
    outs = run(harness, [f"vec {len(v)} " + _tokens(v) for v in vectors])
    for out, v in zip(outs, vectors, strict=True):
        assert out[0] == "vec"
        got, finite = float(out[1]), int(out[2])
        arr = np.array(v, dtype=float)
        assert finite == int(bool(np.all(np.isfinite(arr))))
        if np.any(np.isnan(arr)):
            assert np.isnan(got)
        else:
            assert got == (float(np.max(np.abs(arr))) if len(v) else 0.0)


# ----------------------------------------------------------------- batch driver

TOY_H, LIMIT = 0.125, 1000.0


def _toy(q0: np.ndarray, v0: np.ndarray, steps: int) -> tuple[list[float], int]:
    """The harness's start/step in Python floats: (q_steps or the failing state, failed k)."""
    def bad(q: list[float]) -> bool:
        return not all(abs(x) <= LIMIT for x in q)

    q = [float(x) for x in q0]
    if steps == 0:
        return q, 0
    nxt = [a + TOY_H * b for a, b in zip(q, map(float, v0), strict=True)]
    if bad(nxt):
        return nxt, 1
    prev, q = q, nxt
    for k in range(2, steps + 1):
        nxt = [2.0 * c - p - TOY_H * TOY_H * c for p, c in zip(prev, q, strict=True)]
        if bad(nxt):
            return nxt, k
        prev, q = q, nxt
    return q, 0


@pytest.mark.parametrize("steps", [0, 1, 2, 3, 4, 5, 10, 101])
def test_batch_driver_matches_a_python_loop(harness: tuple[Path, Path], steps: int) -> None:
    rng = np.random.default_rng(steps)
    q0s, v0s = rng.normal(size=(3, 2)), rng.normal(size=(3, 2))
    (out,) = run(harness, [f"batch 3 {steps} " + _tokens([float(v) for v in [*q0s.ravel(), *v0s.ravel()]]
                                                          + [0.0] * 6)])
    assert out[:4] == ["batch", str(VG_OK), "-1", "0"]
    got = np.array([float(t) for t in out[4:]]).reshape(3, 2)
    for b in range(3):
        want, failed = _toy(q0s[b], v0s[b], steps)
        assert failed == 0
        assert got[b].tolist() == want


def test_batch_driver_failures_and_bad_arguments(harness: tuple[Path, Path]) -> None:
    q0s = np.array([[1.0, -1.0], [0.5, 0.25], [2.0, 3.0]])
    fast = np.array([[0.0, 1.0], [0.0, 3000.0], [1.0, 1.0]])   # run 1 crosses LIMIT after its start
    nan = np.array([[0.0, 1.0], [0.0, 1.0], [np.nan, 1.0]])    # run 2 fails at its start
    cases = [
        "batch 3 20 " + _tokens([*q0s.ravel(), *fast.ravel()] + [0.0] * 6),
        "batch 3 20 " + _tokens([*q0s.ravel(), *nan.ravel()] + [0.0] * 6),
        "batch 3 0 " + _tokens([*q0s.ravel(), *nan.ravel()] + [0.0] * 6),
        "batch -1 5",
        "batch 2 -1 " + _tokens([0.0] * 12),
        "batch 0 5",
    ]
    outs = run(harness, cases)
    # The first failing run is named with the state that failed; the runs before it are done.
    for out, v, (run_b, step_k) in ((outs[0], fast, (1, None)), (outs[1], nan, (2, 1))):
        fails = [(b, *_toy(q0s[b], v[b], 20)) for b in range(3)]
        b, _, k = next(f for f in fails if f[2] != 0)
        assert b == run_b and (k == step_k if step_k else k >= 2)
        assert out[:4] == ["batch", str(VG_NONFINITE), str(b), str(k)], (out[:4], fails)
        got = np.array([float(t) for t in out[4:]]).reshape(3, 2)
        for done in range(b):
            assert got[done].tolist() == _toy(q0s[done], v[done], 20)[0]
    # steps = 0: q_final = q_0 and nothing is stepped (not even the NaN start).
    assert outs[2][:4] == ["batch", str(VG_OK), "-1", "0"]
    assert np.array_equal(np.array([float(t) for t in outs[2][4:]]).reshape(3, 2), q0s)
    assert outs[3] == ["batch", str(VG_BAD_ARGUMENT), "-1", "0"]
    assert outs[4][:4] == ["batch", str(VG_BAD_ARGUMENT), "-1", "0"]
    assert outs[5] == ["batch", str(VG_OK), "-1", "0"]


# -------------------------------------------------------------- the file and its sections


def test_numerics_file_is_self_contained() -> None:
    text = NUMERICS.read_text(encoding="utf-8")
    assert set(re.findall(r"#include\s*[<\"]([^>\"]+)[>\"]", text)) == {"math.h"}
    assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", text)
    assert "\r" not in text and "\t" not in text
    for line in text.splitlines():
        # No file-scope objects at all, and every function is static.
        assert not re.match(r"^(static\s+)?(const\s+)?(double|int|long|char)\s+\w+\s*(\[|=|;)", line), line
        if re.match(r"^\w.*\)\s*\{$", line) and not line.startswith("typedef"):
            assert line.startswith("static "), line
    names = set(re.findall(r"^static \w+ \**(\w+)\(", text, re.M))
    assert names == {"vg_finite", "vg_sparse_solve", "vg_sparse_factor", "vg_max_abs", "vg_newton",
                     "vg_simulate_batch"}


USES = {
    "finite": "double x[1] = {0.0};\n    return vg_finite(x, 1) - 1;",
    "sparse_solve": "double x[2] = {1.0, 2.0};\n    const double d[1] = {0.5};\n"
                    "    vg_sparse_solve(1, 2, 0, 0, 0, 0, 0, d, x);\n    return x[0] != 0.5;",
    "sparse_factor": "const int ptr[2] = {0, 0};\n    double d[1] = {2.0}, inv[1], w[3];\n    long row;\n"
                     "    return vg_sparse_factor(1, ptr, 0, d, 0, 0, inv, w, w + 1, w + 2, &row) != VG_OK"
                     " || inv[0] != 0.5;",
    "max_abs": "double x[2] = {1.0, -2.0};\n    return vg_max_abs(x, 2) != 2.0;",
    "newton": "vg_newton_problem pb;\n    double x[1] = {0.0}, g[1], r;\n    long it;\n"
              "    pb.n = 1;\n    pb.residual = 0;\n    pb.solve = 0;\n    pb.tolerance = 1e-12;\n"
              "    pb.max_iterations = 0;\n    return vg_newton(&pb, 0, 1.0, x, g, &it, &r) != VG_NOT_CONVERGED;",
    "simulate_batch": "double w[2];\n    long fi, fs;\n"
                      "    return vg_simulate_batch(1, 0, 0, 0, -1, 0, 0, 0, 0, w, &fi, &fs) != VG_BAD_ARGUMENT;",
}


def test_every_section_alone_is_warning_free(tmp_path: Path) -> None:
    """Each section with what it needs, pasted after <math.h> as a stepper gets it,
    compiles under the strict flags with nothing unused, and runs."""
    sections = numerics_sections()
    assert list(sections) == ["status", "finite", "sparse_solve", "sparse_factor", "max_abs", "newton",
                              "simulate_batch"]
    assert set(USES) == set(sections) - {"status"}
    text = NUMERICS.read_text(encoding="utf-8")
    assert all(body in text for _, body in sections.values())  # verbatim
    for name, use in USES.items():
        body = numerics_source([name])
        source = f"#include <math.h>\n\n{body}\n\nint main(void) {{\n    {use}\n}}\n"
        for opt in ("-O0", "-O2"):
            exe = _compile(tmp_path, source, f"{name}{opt}", [*STRICT, opt])
        assert subprocess.run([str(exe)], check=False, timeout=30).returncode == 0, name


def test_sections_resolve_in_file_order() -> None:
    assert numerics_source(["newton"]).index("vg_max_abs(") < numerics_source(["newton"]).index("vg_newton(")
    assert numerics_source(["newton", "finite"]) == numerics_source(["finite", "newton"])
    got = numerics_source(["newton"])
    for part in ("#define VG_OK 0", "static double vg_max_abs(", "static int vg_newton("):
        assert part in got
    assert "vg_finite" not in got and "vg_sparse_solve" not in got and "@section" not in got
    with pytest.raises(KeyError):
        numerics_source(["nope"])
    bad = ["/* @section a: b */\n/* @end */\n", "/* @section a: */\n", "/* @end */\n",
           "/* @section a: */\n/* @section b: */\n/* @end */\n", "/* @sectionx a */\n"]
    for text in bad:
        with pytest.raises(ValueError):
            numerics_sections(text)
    ok = "x\n/* @section a: */\nA\n/* @end */\ny\n/* @section b: a */\nB\n/* @end */\n"
    assert numerics_sections(ok) == {"a": ((), "A"), "b": (("a",), "B")}
    assert numerics_source(["b"], ok) == "A\n\nB"
