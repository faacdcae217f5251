/*
 * vigen/backends/c/compose.c: the composed map of docs/math.md sections 12 and 13, hand-written.
 *
 * The C backend pastes this file verbatim into every composed or Galerkin <name>.c, after the
 * base stepper (<name>_base.c, which it includes), without the block marked "not pasted"
 * (vigen/backends/c/files.py, compose_source). It is the C port of
 * vigen/backends/python/compose.py, in its order of operations, so that the two agree to
 * round-off per step.
 *
 * It knows nothing of the model: a vg_composition names the stages (their fractions of
 * the step and where each starts) and three callbacks that run the base scheme at one
 * fraction j of the step and at a time t. ctx is the caller's data (the composed work
 * struct), passed through unchanged. The stages run on the base's states (n values); the
 * public states (m values) are their nodes, through three optional hooks: node, embed and
 * guess (a Galerkin stepper's augmented states, docs/math.md section 13; null for a
 * composition, whose states are the public ones). C99, <math.h> only, no allocation, no
 * global state: every function is static, the caller owns every array (``work``, of the
 * size each function states). Tested on its own in tests/test_c_composition.py.
 */
/* >>> not pasted: in a generated file the base stepper's numerics define these */
#include <math.h>
#define VG_OK 0
#define VG_NONFINITE 1
#define VG_NOT_CONVERGED 2
/* <<< not pasted */

/* x_next with p^-(x, x_next) = p for the base at fraction j of the step, with the tables of
 * time t; guess seeds an implicit solve (explicit: unread). VG_OK or the solve's status. */
typedef int (*vg_stage_solve)(void *ctx, int j, double t, const double *x, const double *p, const double *guess,
                              double *x_next);
/* out = p^-(a, b), or the jump p^+(a, b) - p^-(a, b), for the base at fraction j, with the tables
 * of time t; VG_OK, or VG_NONFINITE when out is not finite. */
typedef int (*vg_stage_map)(void *ctx, int j, double t, const double *a, const double *b, double *out);
/* out = the public state of a base state (node), or a base state of a public one (embed). */
typedef void (*vg_layer_map)(void *ctx, const double *in, double *out);
/* out = the seed of an implicit stage's solve from the base state x and the public increment dx. */
typedef void (*vg_layer_guess)(void *ctx, const double *x, const double *dx, double *out);

/* A symmetric composition: stage i (0 .. stages - 1) runs the base at fraction
 * stage_size[i] of the step, on [t + offsets[i] h, t + offsets[i + 1] h] (offsets: stages + 1
 * values, 0 first and 1 last); full is the fraction that is the whole step. p_jump is the
 * interval's impulse p^+ - p^- (no (b - a)/h in it), between two base states; p_minus the
 * base's p^- between two public states (n values out: for a Galerkin stepper the node rows of
 * p^- on the chord, docs/math.md section 13). node, embed and guess: null for the identity
 * (then m == n) and x + dx. */
typedef struct vg_composition {
    long n;                 /* values per base state (and per momentum) */
    long m;                 /* values per public state (and per velocity) */
    int stages;
    const int *stage_size;
    const double *offsets;
    int full;
    double tolerance;       /* the momentum iteration's (newton.tolerance) */
    long max_iterations;    /* ... and its cap (newton.max_iterations) */
    vg_stage_solve solve;
    vg_stage_map p_jump;
    vg_stage_map p_minus;
    vg_layer_map node;      /* base state (n) -> public state (m); null: a copy */
    vg_layer_map embed;     /* public state (m) -> base state (n); null: a copy */
    vg_layer_guess guess;   /* null: x + dx */
} vg_composition;

/* 1 if x[0 .. n-1] are all finite. */
static int vg_compose_finite(const double *x, long n) {
    long k;
    for (k = 0; k < n; ++k) {
        if (!isfinite(x[k])) {
            return 0;
        }
    }
    return 1;
}

/* max |x_k| (NaN if some x_k is NaN). */
static double vg_compose_max_abs(const double *x, long n) {
    double m = 0.0;
    long k;
    for (k = 0; k < n; ++k) {
        const double a = fabs(x[k]);
        if (isnan(a) || a > m) {
            m = a;
        }
    }
    return m;
}

/* q (m values) <- the public state of the base state z. */
static void vg_compose_node(const vg_composition *c, void *ctx, const double *z, double *q) {
    long k;
    if (c->node != 0) {
        c->node(ctx, z, q);
        return;
    }
    for (k = 0; k < c->m; ++k) {
        q[k] = z[k];
    }
}

/* z (n values) <- the base state of the public state q. */
static void vg_compose_embed(const vg_composition *c, void *ctx, const double *q, double *z) {
    long k;
    if (c->embed != 0) {
        c->embed(ctx, q, z);
        return;
    }
    for (k = 0; k < c->n; ++k) {
        z[k] = q[k];
    }
}

/*
 * One composed step of size h from (x, p) at time t, in place: for each stage i, with the
 * fraction g = offsets[i + 1] - offsets[i] and the tables of t + offsets[i] h, solve
 * p^-(x, x'; g h) = p from the guess x + g h v (the guess hook's), then
 * p <- p + (p^+ - p^-)(x, x'; g h) (which is p^+(x, x') without its (x' - x)/h: round-off in x'
 * does not enter p amplified by 1/h), v <- (node(x') - node(x)) / (g h), x <- x'. x and p: n
 * values, v: m. v only seeds implicit solves; on return it is the last stage's chord velocity.
 * VG_NONFINITE when x or p is not finite after a stage, or a callback's status. work: 3 n values.
 */
static int vg_compose_advance(const vg_composition *c, void *ctx, double t, double h, double *x, double *p,
                              double *v, double *work) {
    const long n = c->n, m = c->m;
    double *guess = work, *next = work + n, *jump = work + 2 * n;
    long k;
    int i, status;
    for (i = 0; i < c->stages; ++i) {
        const int j = c->stage_size[i];
        const double ti = t + c->offsets[i] * h;
        const double gh = (c->offsets[i + 1] - c->offsets[i]) * h;
        if (c->guess == 0) {
            for (k = 0; k < n; ++k) {
                guess[k] = x[k] + gh * v[k];
            }
        } else {
            for (k = 0; k < m; ++k) {
                next[k] = gh * v[k];  /* the increment dx, before the solve writes next */
            }
            c->guess(ctx, x, next, guess);
        }
        status = c->solve(ctx, j, ti, x, p, guess, next);
        if (status != VG_OK) {
            return status;
        }
        status = c->p_jump(ctx, j, ti, x, next, jump);
        if (status != VG_OK) {
            return status;
        }
        for (k = 0; k < n; ++k) {
            p[k] = p[k] + jump[k];
        }
        vg_compose_node(c, ctx, x, guess);  /* guess and jump are free: the nodes of x and x' */
        vg_compose_node(c, ctx, next, jump);
        for (k = 0; k < m; ++k) {
            v[k] = (jump[k] - guess[k]) / gh;
        }
        for (k = 0; k < n; ++k) {
            x[k] = next[k];
        }
        if (!vg_compose_finite(x, n) || !vg_compose_finite(p, n)) {
            return VG_NONFINITE;
        }
    }
    return VG_OK;
}

/* x <- embed(q), p <- from, v <- v0, then one composed step from time t (vg_compose_advance). */
static int vg_compose_from(const vg_composition *c, void *ctx, double t, double h, const double *q,
                           const double *from, const double *v0, double *x, double *p, double *v, double *work) {
    long k;
    vg_compose_embed(c, ctx, q, x);
    for (k = 0; k < c->n; ++k) {
        p[k] = from[k];
    }
    for (k = 0; k < c->m; ++k) {
        v[k] = v0[k];
    }
    return vg_compose_advance(c, ctx, t, h, x, p, v, work);
}

/*
 * The momenta (p_a, p_b) of the composed map between the public states q_prev (at time t_prev)
 * and q (docs/math.md section 12.3): the composed step from (embed(q_prev), p_a) lands on a
 * state whose node is q and arrives with p_b. From p_a = p^-_h(q_prev, q), the base's p^- over
 * the whole step, iterate p_a <- p_a + p^-_h(q_prev, q) - p^-_h(q_prev, x(p_a)), x(p_a) the
 * node the step lands on. It stops when the update is at most tolerance (1 + max|p_a|) (the
 * update applied, and one more step from it gives p_b), or when the landing gap
 * max|x(p_a) - q| is at most tolerance (1 + max|q|) and the update no longer halves: at
 * round-off, where the update's floor m |q| eps / h can be above the first test.
 * VG_NOT_CONVERGED after max_iterations updates, VG_NONFINITE for an update, a gap or a p_b
 * that is not finite, or a callback's status. Each step is seeded with v = (q - q_prev) / h.
 * q_prev, q: m values; p_a, p_b: n. work: 6 n + 2 m values.
 */
static int vg_compose_momenta(const vg_composition *c, void *ctx, double t_prev, double h, const double *q_prev,
                              const double *q, double *p_a, double *p_b, double *work) {
    const long n = c->n, m = c->m;
    double *target = work, *x = work + n, *dp = work + 2 * n, *v0 = work + 3 * n, *v = v0 + m;
    double *step_work = v + m;
    const double scale = 1.0 + vg_compose_max_abs(q, m);
    double previous = HUGE_VAL;
    long it, k;
    int status;
    status = c->p_minus(ctx, c->full, t_prev, q_prev, q, target);
    if (status != VG_OK) {
        return status;
    }
    for (k = 0; k < n; ++k) {
        p_a[k] = target[k];
    }
    for (k = 0; k < m; ++k) {
        v0[k] = (q[k] - q_prev[k]) / h;
    }
    for (it = 0; it < c->max_iterations; ++it) {
        double size, gap = 0.0, next = 0.0;
        status = vg_compose_from(c, ctx, t_prev, h, q_prev, p_a, v0, x, p_b, v, step_work);
        if (status != VG_OK) {
            return status;
        }
        vg_compose_node(c, ctx, x, v);  /* the landing node (v, the step's velocity, is not read) */
        status = c->p_minus(ctx, c->full, t_prev, q_prev, v, dp);
        if (status != VG_OK) {
            return status;
        }
        for (k = 0; k < n; ++k) {
            dp[k] = target[k] - dp[k];
        }
        for (k = 0; k < m; ++k) {
            const double d = fabs(v[k] - q[k]);
            if (isnan(d) || d > gap) {
                gap = d;
            }
        }
        size = vg_compose_max_abs(dp, n);
        if (!isfinite(size) || !isfinite(gap) || !vg_compose_finite(p_b, n)) {
            return VG_NONFINITE;
        }
        for (k = 0; k < n; ++k) {  /* max |p_a + dp| */
            const double a = fabs(p_a[k] + dp[k]);
            if (isnan(a) || a > next) {
                next = a;
            }
        }
        if (size <= c->tolerance * (1.0 + next)) {
            for (k = 0; k < n; ++k) {
                p_a[k] = p_a[k] + dp[k];
            }
            return vg_compose_from(c, ctx, t_prev, h, q_prev, p_a, v0, x, p_b, v, step_work);
        }
        if (gap <= c->tolerance * scale && size >= 0.5 * previous) {
            return VG_OK;  /* at round-off: p_b is the step's from this p_a */
        }
        for (k = 0; k < n; ++k) {
            p_a[k] = p_a[k] + dp[k];
        }
        previous = size;
    }
    return VG_NOT_CONVERGED;
}

/*
 * steps composed steps from (x, p, v) at time t0, in place: step k (1 .. steps) from time
 * t0 + (k - 1) h. traj != 0: node(q_k) is written to traj + (k - 1) m. On failure *failed_step
 * is k, the index of the state that failed (q_1 .. q_{k-1} are written), and the status is
 * returned; on success *failed_step is 0. work: 3 n values.
 */
static int vg_compose_run(const vg_composition *c, void *ctx, double t0, double h, double *x, double *p,
                          double *v, long steps, double *traj, long *failed_step, double *work) {
    long k;
    *failed_step = 0;
    for (k = 1; k <= steps; ++k) {
        const int status = vg_compose_advance(c, ctx, t0 + (double)(k - 1) * h, h, x, p, v, work);
        if (status != VG_OK) {
            *failed_step = k;
            return status;
        }
        if (traj != 0) {
            vg_compose_node(c, ctx, x, traj + (k - 1) * c->m);
        }
    }
    return VG_OK;
}
