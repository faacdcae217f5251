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

/* @section sparse_solve: */
/*
 * x <- B^{-1} x in place, with P B P^T = L U as vigen.factor.SparseFactor holds it:
 * row k of L (unit diagonal) and column k of U share the columns cols[ptr[k] ..
 * ptr[k+1]-1] (ascending, < k), l[p] = L[k][cols[p]], u[p] = U[cols[p]][k],
 * inv_diag[k] = 1 / U[k][k], and row k of the permuted system is row perm[k] of B.
 * x holds size rows of width values each, so a Kronecker B = B_s (x) I_n is solved
 * with the s x s factor and width n.
 *
 * The permutation comes folded into offsets: row k of the permuted system is at
 * x + roff[k] (roff[k] = perm[k] * width; roff == 0: k * width), and the row that
 * entry p refers to at x + off[p] (off[p] = perm[cols[p]] * width): one load per
 * entry instead of two. ptr == 0 stands for L = I, U diagonal (a local scheme: off,
 * l, u unread).
 *
 * The operations of vigen.sparse.substitute, in its order: forward y_k -= L[k][j] y_j,
 * then from the last row y_k *= 1 / U[k][k], y_j -= U[j][k] y_k; the components of a
 * row are independent and kept in locals (widths 1, 2, 3 written out, others in
 * chunks), which changes no operation. Work is linear in the factor's entries; no
 * matrix is formed.
 */
#define VG_SOLVE_CHUNK 8
static void vg_sparse_solve(long size, long width, const int *roff, const int *ptr, const int *off,
                            const double *l, const double *u, const double *inv_diag, double *x) {
    long k, p, c, c0;
    if (ptr == 0) {
        for (k = 0; k < size; ++k) {
            double *xk = x + (roff ? roff[k] : k * width);
            for (c = 0; c < width; ++c) {
                xk[c] *= inv_diag[k];
            }
        }
        return;
    }
    if (width == 1) {
        for (k = 0; k < size; ++k) {
            double *xk = x + (roff ? roff[k] : k);
            double a0 = xk[0];
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                a0 -= l[p] * x[off[p]];
            }
            xk[0] = a0;
        }
        for (k = size - 1; k >= 0; --k) {
            double *xk = x + (roff ? roff[k] : k);
            const double v0 = xk[0] * inv_diag[k];
            xk[0] = v0;
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                x[off[p]] -= u[p] * v0;
            }
        }
        return;
    }
    if (width == 2) {
        for (k = 0; k < size; ++k) {
            double *xk = x + (roff ? roff[k] : k * 2);
            double a0 = xk[0], a1 = xk[1];
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                const double *xj = x + off[p];
                a0 -= l[p] * xj[0];
                a1 -= l[p] * xj[1];
            }
            xk[0] = a0;
            xk[1] = a1;
        }
        for (k = size - 1; k >= 0; --k) {
            double *xk = x + (roff ? roff[k] : k * 2);
            const double v0 = xk[0] * inv_diag[k], v1 = xk[1] * inv_diag[k];
            xk[0] = v0;
            xk[1] = v1;
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                double *xj = x + off[p];
                xj[0] -= u[p] * v0;
                xj[1] -= u[p] * v1;
            }
        }
        return;
    }
    if (width == 3) {
        for (k = 0; k < size; ++k) {
            double *xk = x + (roff ? roff[k] : k * 3);
            double a0 = xk[0], a1 = xk[1], a2 = xk[2];
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                const double *xj = x + off[p];
                a0 -= l[p] * xj[0];
                a1 -= l[p] * xj[1];
                a2 -= l[p] * xj[2];
            }
            xk[0] = a0;
            xk[1] = a1;
            xk[2] = a2;
        }
        for (k = size - 1; k >= 0; --k) {
            double *xk = x + (roff ? roff[k] : k * 3);
            const double v0 = xk[0] * inv_diag[k], v1 = xk[1] * inv_diag[k], v2 = xk[2] * inv_diag[k];
            xk[0] = v0;
            xk[1] = v1;
            xk[2] = v2;
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                double *xj = x + off[p];
                xj[0] -= u[p] * v0;
                xj[1] -= u[p] * v1;
                xj[2] -= u[p] * v2;
            }
        }
        return;
    }
    for (c0 = 0; c0 < width; c0 += VG_SOLVE_CHUNK) {
        const long nc = width - c0 < VG_SOLVE_CHUNK ? width - c0 : VG_SOLVE_CHUNK;
        for (k = 0; k < size; ++k) {
            double *xk = x + (roff ? roff[k] : k * width) + c0;
            double acc[VG_SOLVE_CHUNK];
            for (c = 0; c < nc; ++c) {
                acc[c] = xk[c];
            }
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                const double *xj = x + off[p] + c0;
                const double lkj = l[p];
                for (c = 0; c < nc; ++c) {
                    acc[c] -= lkj * xj[c];
                }
            }
            for (c = 0; c < nc; ++c) {
                xk[c] = acc[c];
            }
        }
        for (k = size - 1; k >= 0; --k) {
            double *xk = x + (roff ? roff[k] : k * width) + c0;
            double v[VG_SOLVE_CHUNK];
            for (c = 0; c < nc; ++c) {
                v[c] = xk[c] * inv_diag[k];
                xk[c] = v[c];
            }
            for (p = ptr[k]; p < ptr[k + 1]; ++p) {
                double *xj = x + off[p] + c0;
                const double ujk = u[p];
                for (c = 0; c < nc; ++c) {
                    xj[c] -= ujk * v[c];
                }
            }
        }
    }
}
/* @end */

/* @section sparse_factor: status */
/*
 * Factor in place, A on the pattern (ptr, cols) -> L, U: a port of
 * vigen.sparse.factor_numbers, same loops in the same order, so the same A gives the
 * same bits. diag[k] = A[k][k]; for p in ptr[k] .. ptr[k+1]-1 and j = cols[p] (< k),
 * lower[p] = A[k][j] and upper[p] = A[j][k]. On return lower[p] = L[k][j],
 * upper[p] = U[j][k], diag[k] = U[k][k], inv[k] = 1 / U[k][k]. xr, xc and scale are
 * work vectors of size values (any contents on entry).
 *
 * VG_OK, or VG_SINGULAR when a pivot is zero, not finite, has no finite reciprocal or is
 * at most VG_PIVOT_RATIO times the largest entry of its row and column of A (*row is
 * then that row of the permuted system), or when an entry of L or U is not finite
 * (*row = -1). The numbers are then unspecified.
 */
#define VG_PIVOT_RATIO 1e-12
static int vg_sparse_factor(long size, const int *ptr, const int *cols, double *diag, double *lower,
                            double *upper, double *inv, double *xr, double *xc, double *scale, long *row) {
    long k, p, q;
    const long nnz = ptr[size];
    *row = -1;
    for (k = 0; k < size; ++k) {
        xr[k] = 0.0;
        xc[k] = 0.0;
        scale[k] = 0.0;
    }
    for (k = 0; k < size; ++k) {
        double a = fabs(diag[k]);
        if (a > scale[k]) {
            scale[k] = a;
        }
        for (p = ptr[k]; p < ptr[k + 1]; ++p) {
            const long j = cols[p];
            const double al = fabs(lower[p]), au = fabs(upper[p]);
            /* Python's max(abs(l), abs(u)): the first unless the second is larger. */
            a = au > al ? au : al;
            if (a > scale[k]) {
                scale[k] = a;
            }
            if (a > scale[j]) {
                scale[j] = a;
            }
        }
    }
    for (k = 0; k < size; ++k) {
        const long p0 = ptr[k], p1 = ptr[k + 1];
        double d, r = 0.0;
        int ok;
        for (p = p0; p < p1; ++p) {
            const long j = cols[p];
            xr[j] = lower[p];
            xc[j] = upper[p];
        }
        d = diag[k];
        for (p = p0; p < p1; ++p) {
            const long j = cols[p];
            double sl = xr[j];
            double su = xc[j];
            for (q = ptr[j]; q < ptr[j + 1]; ++q) {
                const long i = cols[q];
                sl -= xr[i] * upper[q];
                su -= lower[q] * xc[i];
            }
            sl *= inv[j];
            xr[j] = sl;
            xc[j] = su;
            d -= sl * su;
        }
        for (p = p0; p < p1; ++p) {
            const long j = cols[p];
            lower[p] = xr[j];
            upper[p] = xc[j];
            xr[j] = 0.0;
            xc[j] = 0.0;
        }
        ok = d != 0.0 && fabs(d) > VG_PIVOT_RATIO * scale[k] && fabs(d) < HUGE_VAL;
        if (ok) {
            r = 1.0 / d;
            ok = fabs(r) < HUGE_VAL;
        }
        if (!ok) {
            *row = k;
            return VG_SINGULAR;
        }
        diag[k] = d;
        inv[k] = r;
    }
    for (p = 0; p < nnz; ++p) {
        if (!(fabs(lower[p]) < HUGE_VAL) || !(fabs(upper[p]) < HUGE_VAL)) {
            return VG_SINGULAR;
        }
    }
    return VG_OK;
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

/* @section newton: status max_abs */
/* g = F(x) (n values); ctx is the problem's data. */
typedef void (*vg_newton_map)(const void *ctx, const double *x, double *g);
/* g <- dF/dx(x)^{-1} g; VG_OK, or VG_SINGULAR when the Jacobian cannot be factored. */
typedef int (*vg_newton_solve)(const void *ctx, const double *x, double *g);

/* A system F(x) = 0 of n equations and the iteration's limits. */
typedef struct vg_newton_problem {
    long n;
    vg_newton_map residual;
    vg_newton_solve solve;
    double tolerance;
    long max_iterations;
} vg_newton_problem;

/*
 * Solve F(x) = 0 by Newton with the exact Jacobian; x holds the guess on entry and the
 * last iterate on return. Converged (VG_OK) when max|F(x)| <= tolerance * scale or the
 * update is max|dx| <= tolerance (1 + max|x|). Otherwise VG_NOT_CONVERGED after
 * max_iterations, VG_NONFINITE when F(x) is not finite (x is then the point where it
 * was evaluated), VG_SINGULAR when the Jacobian is. g (n) is a work array; *iterations
 * is the number of residuals evaluated and *residual the last max|F(x)| (infinite if
 * none was).
 */
static int vg_newton(const vg_newton_problem *pb, const void *ctx, double scale, double *x, double *g,
                     long *iterations, double *residual) {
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
        if (pb->solve(ctx, x, g) != VG_OK) {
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
/* q_1 from (q_0, v_0), and q_{k+1} from (q_{k-1}, q_k): a stepper's start and step; ctx is
 * the stepper's data (its work struct, or 0). */
typedef int (*vg_start_fn)(const void *ctx, const double *q0, const double *v0, double *q1);
typedef int (*vg_step_fn)(const void *ctx, const double *q_prev, const double *q, double *q_next);

/*
 * count independent runs of steps steps with n values per state: q_final[b] (at
 * q_final + b * n) = q_steps of the run from (q0s[b], v0s[b]). Stops at the first run
 * whose start or step returns a status other than VG_OK and returns that status with
 * *failed_index = b and *failed_step = k (the index of the state that failed); on
 * success both are -1 and 0 (either pointer may be 0: not reported). VG_BAD_ARGUMENT if
 * count or steps < 0. work holds 2 n
 * values: the states live in three rotating slots, q_k in slot (steps - k) mod 3, and
 * slot 0 is q_final[b], so nothing is copied.
 */
static int vg_simulate_batch(long n, vg_start_fn start, vg_step_fn step, const void *ctx, long count,
                             const double *q0s, const double *v0s, long steps, double *q_final, double *work,
                             long *failed_index, long *failed_step) {
    long b, k, unused_index, unused_step;
    if (failed_index == 0) {
        failed_index = &unused_index;
    }
    if (failed_step == 0) {
        failed_step = &unused_step;
    }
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
            status = start(ctx, prev, v0s + b * n, cur);
            failed = 1;
        }
        for (k = 2; status == VG_OK && k <= steps; ++k) {
            double *spare = prev;  /* the slot of q_{k-2} takes q_{k+1} */
            status = step(ctx, prev, cur, next);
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
