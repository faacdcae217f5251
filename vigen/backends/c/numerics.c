/*
 * vigen/backends/c/numerics.c: the hand-written numerics of the generated C steppers.
 *
 * The C backend pastes the sections of this file verbatim into every generated
 * <name>.c (vigen/backends/c/files.py, numerics_source): only the sections a stepper
 * uses, each with the sections it needs, so no static function is left unused. A
 * section runs from its marker line, the comment "@section NAME: NEEDS...", to the
 * comment "@end"; text outside the sections (this comment, the #include) is not pasted.
 *
 * C99, <math.h> only, no allocation, no global state: every function is static, sizes
 * are arguments and work arrays belong to the caller. A generated file calls each of
 * them from one place with constant sizes, tables and callbacks, so the compiler
 * specializes them (inlined, or cloned with the constants folded in; the callbacks
 * become direct calls). Tested on their own in tests/test_c_numerics.py.
 */
#include <math.h>

/* @section status: */
/* Status codes: the generated header's <NAME>_OK .. <NAME>_BAD_ARGUMENT have these
 * values (the generated file checks it at compile time); VG_SINGULAR is internal. */
#define VG_OK 0
#define VG_NONFINITE 1
#define VG_NOT_CONVERGED 2
#define VG_BAD_ARGUMENT 3
#define VG_SINGULAR 4
/* @end */

/* @section finite: */
/* 1 if x[0 .. count-1] are all finite, else 0. */
static int vg_finite(const double *x, long count) {
    long k;
    for (k = 0; k < count; ++k) {
        if (!isfinite(x[k])) {
            return 0;
        }
    }
    return 1;
}
/* @end */

/* @section envelope_solve: */
/*
 * x <- B^{-1} x in place, with P B P^T = L U in envelope storage, as
 * vigen.factor.EnvelopeFactor holds it: row k of L (unit diagonal) has columns
 * first[k] .. k-1 at l[start[k] ..], column k of U has rows first[k] .. k-1 at
 * u[start[k] ..], inv_diag[k] = 1 / U[k][k], and row k of the permuted system is row
 * perm[k] of B. x holds size rows of width values each (row r at x + r * width), so a
 * Kronecker B = B_s (x) I_n is solved with the s x s factor and width n.
 *
 * perm == 0 stands for the identity; first == 0 for an empty envelope (L = I, U
 * diagonal: a local scheme), and then start, l and u are not read.
 *
 * Forward substitution y_k = x_{perm[k]} - sum_j L_kj y_j, then back substitution
 * from the last row: y_k <- y_k / U_kk, y_j <- y_j - U_jk y_k. Work is linear in the
 * envelope; no matrix is formed.
 */
static void vg_envelope_solve(long size, long width, const int *perm, const int *first, const int *start,
                              const double *l, const double *u, const double *inv_diag, double *x) {
    long k, j, c;
    if (first == 0) {
        for (k = 0; k < size; ++k) {
            double *xk = x + (perm ? perm[k] : k) * width;
            for (c = 0; c < width; ++c) {
                xk[c] *= inv_diag[k];
            }
        }
        return;
    }
    for (k = 0; k < size; ++k) {
        double *xk = x + (perm ? perm[k] : k) * width;
        for (j = first[k]; j < k; ++j) {
            const double *xj = x + (perm ? perm[j] : j) * width;
            const double lkj = l[start[k] + j - first[k]];
            for (c = 0; c < width; ++c) {
                xk[c] -= lkj * xj[c];
            }
        }
    }
    for (k = size - 1; k >= 0; --k) {
        double *xk = x + (perm ? perm[k] : k) * width;
        for (c = 0; c < width; ++c) {
            xk[c] *= inv_diag[k];
        }
        for (j = first[k]; j < k; ++j) {
            double *xj = x + (perm ? perm[j] : j) * width;
            const double ujk = u[start[k] + j - first[k]];
            for (c = 0; c < width; ++c) {
                xj[c] -= ujk * xk[c];
            }
        }
    }
}
/* @end */

/* @section max_abs: */
/* max |x_k| over x[0 .. count-1] (0 if count is 0), NaN if any x_k is NaN. */
static double vg_max_abs(const double *x, long count) {
    double m = 0.0;
    long k;
    for (k = 0; k < count; ++k) {
        const double a = fabs(x[k]);
        if (isnan(a) || a > m) {
            m = a;
        }
    }
    return m;
}
/* @end */

/* @section lu_solve: status */
/*
 * Solve A y = b for the dense n x n row-major A, in place: b <- y, A is overwritten.
 * LU with partial pivoting (rows of A and b swapped as it goes). VG_OK, or
 * VG_SINGULAR if a pivot column is zero or not finite (b is then unspecified).
 */
static int vg_lu_solve(long n, double *a, double *b) {
    long k, r, c;
    for (k = 0; k < n; ++k) {
        double *ak = a + k * n;
        long p = k;
        double best = fabs(ak[k]);
        for (r = k + 1; r < n; ++r) {
            if (fabs(a[r * n + k]) > best) {
                best = fabs(a[r * n + k]);
                p = r;
            }
        }
        if (!(best > 0.0) || !isfinite(best)) {
            return VG_SINGULAR;
        }
        if (p != k) {
            double *ap = a + p * n;
            double t;
            for (c = 0; c < n; ++c) {
                t = ak[c];
                ak[c] = ap[c];
                ap[c] = t;
            }
            t = b[k];
            b[k] = b[p];
            b[p] = t;
        }
        for (r = k + 1; r < n; ++r) {
            double *ar = a + r * n;
            const double f = ar[k] / ak[k];
            if (f != 0.0) {
                for (c = k + 1; c < n; ++c) {
                    ar[c] -= f * ak[c];
                }
                b[r] -= f * b[k];
            }
        }
    }
    for (k = n - 1; k >= 0; --k) {
        const double *ak = a + k * n;
        double acc = b[k];
        for (c = k + 1; c < n; ++c) {
            acc -= ak[c] * b[c];
        }
        b[k] = acc / ak[k];
    }
    return VG_OK;
}
/* @end */

/* @section newton: status max_abs lu_solve */
/* out = F(x) (n values) or dF/dx (n x n, row-major); ctx is the problem's data. */
typedef void (*vg_newton_map)(const void *ctx, const double *x, double *out);

/* A system F(x) = 0 of n equations and the iteration's limits. */
typedef struct vg_newton_problem {
    long n;
    vg_newton_map residual;
    vg_newton_map jacobian;
    double tolerance;
    long max_iterations;
} vg_newton_problem;

/*
 * Solve F(x) = 0 by Newton with the exact Jacobian; x holds the guess on entry and the
 * last iterate on return. Converged (VG_OK) when max|F(x)| <= tolerance * scale or the
 * update is max|dx| <= tolerance (1 + max|x|). Otherwise VG_NOT_CONVERGED after
 * max_iterations, VG_NONFINITE when F(x) is not finite (x is then the point where it
 * was evaluated), VG_SINGULAR when the Jacobian is. g (n) and jac (n * n) are work
 * arrays; *iterations is the number of residuals evaluated and *residual the last
 * max|F(x)| (infinite if none was).
 */
static int vg_newton(const vg_newton_problem *pb, const void *ctx, double scale, double *x, double *g,
                     double *jac, long *iterations, double *residual) {
    const long n = pb->n;
    long it, k;
    *iterations = 0;
    *residual = HUGE_VAL;
    for (it = 1; it <= pb->max_iterations; ++it) {
        double norm;
        pb->residual(ctx, x, g);
        norm = vg_max_abs(g, n);
        *iterations = it;
        *residual = norm;
        if (!isfinite(norm)) {
            return VG_NONFINITE;
        }
        if (norm <= pb->tolerance * scale) {
            return VG_OK;
        }
        pb->jacobian(ctx, x, jac);
        if (vg_lu_solve(n, jac, g) != VG_OK) {
            return VG_SINGULAR;
        }
        /* g = J^{-1} F(x), so dx = -g. */
        for (k = 0; k < n; ++k) {
            x[k] -= g[k];
        }
        if (vg_max_abs(g, n) <= pb->tolerance * (1.0 + vg_max_abs(x, n))) {
            return VG_OK;
        }
    }
    return VG_NOT_CONVERGED;
}
/* @end */

/* @section simulate_batch: status */
/* q_1 from (q_0, v_0), and q_{k+1} from (q_{k-1}, q_k): a stepper's start and step. */
typedef int (*vg_start_fn)(const double *q0, const double *v0, double *q1);
typedef int (*vg_step_fn)(const double *q_prev, const double *q, double *q_next);

/*
 * count independent runs of steps steps with n values per state: q_final[b] (at
 * q_final + b * n) = q_steps of the run from (q0s[b], v0s[b]). Stops at the first run
 * whose start or step returns a status other than VG_OK and returns that status with
 * *failed_index = b and *failed_step = k (the index of the state that failed); on
 * success both are -1 and 0. VG_BAD_ARGUMENT if count or steps < 0. work holds 2 n
 * values: the states live in three rotating slots, q_k in slot (steps - k) mod 3, and
 * slot 0 is q_final[b], so nothing is copied.
 */
static int vg_simulate_batch(long n, vg_start_fn start, vg_step_fn step, long count, const double *q0s,
                             const double *v0s, long steps, double *q_final, double *work, long *failed_index,
                             long *failed_step) {
    long b, k;
    *failed_index = -1;
    *failed_step = 0;
    if (count < 0 || steps < 0) {
        return VG_BAD_ARGUMENT;
    }
    for (b = 0; b < count; ++b) {
        double *slot[3], *prev, *cur, *next;
        int status = VG_OK;
        long failed = 0;
        slot[0] = q_final + b * n;
        slot[1] = work;
        slot[2] = work + n;
        /* q_0, q_1, q_2 in slots steps, steps - 1, steps - 2 (= steps + 1) mod 3 */
        prev = slot[steps % 3];
        cur = slot[(steps + 2) % 3];
        next = slot[(steps + 1) % 3];
        for (k = 0; k < n; ++k) {
            prev[k] = q0s[b * n + k];
        }
        if (steps >= 1) {
            status = start(prev, v0s + b * n, cur);
            failed = 1;
        }
        for (k = 2; status == VG_OK && k <= steps; ++k) {
            double *spare = prev;  /* the slot of q_{k-2} takes q_{k+1} */
            status = step(prev, cur, next);
            failed = k;
            prev = cur;
            cur = next;
            next = spare;
        }
        if (status != VG_OK) {
            *failed_index = b;
            *failed_step = failed;
            return status;
        }
    }
    return VG_OK;
}
/* @end */
