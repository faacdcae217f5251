/*
 * Hand-written reference stepper for the paper's triangle (benchmarks/bench_step.py).
 *
 * Trapezoidal/trapezoidal forced VI (docs/math.md section 4), unit masses, d = 10, w = 1:
 *   (M + h/2 Lbar) q_{k+1} = 2 M q_k - (M - h/2 Lbar) q_{k-1} - h^2 grad V(q_k),
 * Lbar = L (x) I_2 with the triangle's Laplacian L, the 3 x 3 inverse of I + h/2 L
 * computed once per call. Legendre start:
 *   q_1 = q_0 + h (M + h/2 Lbar)^{-1} (M v_0 - h/2 grad V(q_0)).
 * No finiteness checks (the generated stepper checks every state).
 */
#include <math.h>

#define S 3
#define D 2

static const int EI[3] = {0, 1, 0};
static const int EJ[3] = {1, 2, 2};

static void grad_v(const double *q, double dist2, double *g) {
    int e, a;
    for (a = 0; a < S * D; ++a) {
        g[a] = 0.0;
    }
    for (e = 0; e < 3; ++e) {
        const int i = EI[e], j = EJ[e];
        const double dx = q[i * D] - q[j * D], dy = q[i * D + 1] - q[j * D + 1];
        const double c = dx * dx + dy * dy - dist2;
        g[i * D] += c * dx;
        g[i * D + 1] += c * dy;
        g[j * D] -= c * dx;
        g[j * D + 1] -= c * dy;
    }
}

static void inverse3(double m[3][3], double inv[3][3]) {
    const double det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                     - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                     + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    inv[0][0] = (m[1][1] * m[2][2] - m[1][2] * m[2][1]) / det;
    inv[0][1] = (m[0][2] * m[2][1] - m[0][1] * m[2][2]) / det;
    inv[0][2] = (m[0][1] * m[1][2] - m[0][2] * m[1][1]) / det;
    inv[1][0] = (m[1][2] * m[2][0] - m[1][0] * m[2][2]) / det;
    inv[1][1] = (m[0][0] * m[2][2] - m[0][2] * m[2][0]) / det;
    inv[1][2] = (m[0][2] * m[1][0] - m[0][0] * m[1][2]) / det;
    inv[2][0] = (m[1][0] * m[2][1] - m[1][1] * m[2][0]) / det;
    inv[2][1] = (m[0][1] * m[2][0] - m[0][0] * m[2][1]) / det;
    inv[2][2] = (m[0][0] * m[1][1] - m[0][1] * m[1][0]) / det;
}

int handwritten_triangle_simulate(const double *q0, const double *v0, long steps, double h, double *traj) {
    static const double L[3][3] = {{2.0, -1.0, -1.0}, {-1.0, 2.0, -1.0}, {-1.0, -1.0, 2.0}};
    const double dist2 = 100.0, hh = h * h, h2 = 0.5 * h;
    double A[3][3], Ai[3][3], g[S * D], r[S * D];
    long k;
    int i, j, a;
    for (i = 0; i < 3; ++i) {
        for (j = 0; j < 3; ++j) {
            A[i][j] = (i == j ? 1.0 : 0.0) + h2 * L[i][j];
        }
    }
    inverse3(A, Ai);
    for (a = 0; a < S * D; ++a) {
        traj[a] = q0[a];
    }
    if (steps < 1) {
        return 0;
    }
    grad_v(q0, dist2, g);
    for (a = 0; a < S * D; ++a) {
        r[a] = v0[a] - h2 * g[a];
    }
    for (i = 0; i < S; ++i) {
        for (a = 0; a < D; ++a) {
            traj[S * D + i * D + a] = q0[i * D + a]
                + h * (Ai[i][0] * r[a] + Ai[i][1] * r[D + a] + Ai[i][2] * r[2 * D + a]);
        }
    }
    for (k = 2; k <= steps; ++k) {
        const double *qp = traj + (k - 2) * S * D, *q = traj + (k - 1) * S * D;
        double *qn = traj + k * S * D;
        grad_v(q, dist2, g);
        for (i = 0; i < S; ++i) {
            for (a = 0; a < D; ++a) {
                const double lqp = L[i][0] * qp[a] + L[i][1] * qp[D + a] + L[i][2] * qp[2 * D + a];
                r[i * D + a] = 2.0 * q[i * D + a] - qp[i * D + a] + h2 * lqp - hh * g[i * D + a];
            }
        }
        for (i = 0; i < S; ++i) {
            for (a = 0; a < D; ++a) {
                qn[i * D + a] = Ai[i][0] * r[a] + Ai[i][1] * r[D + a] + Ai[i][2] * r[2 * D + a];
            }
        }
    }
    return 0;
}

/* M qddot = -grad V(q) - Lbar qdot for the triangle (unit masses, w = 1): a = -g - L v. */
static void accel(const double *q, const double *v, double dist2, double *acc) {
    static const double L[3][3] = {{2.0, -1.0, -1.0}, {-1.0, 2.0, -1.0}, {-1.0, -1.0, 2.0}};
    double g[S * D];
    int i, a;
    grad_v(q, dist2, g);
    for (i = 0; i < S; ++i) {
        for (a = 0; a < D; ++a) {
            acc[i * D + a] = -g[i * D + a] - (L[i][0] * v[a] + L[i][1] * v[D + a] + L[i][2] * v[2 * D + a]);
        }
    }
}

/*
 * Classical RK4 on (q, v) for the same model (benchmarks/work_precision_order.py): four
 * evaluations of the acceleration per step; traj[k] = q_k for k = 0 .. steps, every
 * stride-th state only (traj holds steps / stride + 1 states), so long runs need little memory.
 */
int handwritten_triangle_rk4(const double *q0, const double *v0, long steps, double h, long stride, double *traj) {
    const double dist2 = 100.0;
    double q[S * D], v[S * D], kq[4][S * D], kv[4][S * D], qt[S * D], vt[S * D];
    long k;
    int a, st;
    static const double c[4] = {0.0, 0.5, 0.5, 1.0};
    for (a = 0; a < S * D; ++a) {
        q[a] = q0[a];
        v[a] = v0[a];
        traj[a] = q[a];
    }
    for (k = 1; k <= steps; ++k) {
        for (st = 0; st < 4; ++st) {
            for (a = 0; a < S * D; ++a) {
                qt[a] = st ? q[a] + c[st] * h * kq[st - 1][a] : q[a];
                vt[a] = st ? v[a] + c[st] * h * kv[st - 1][a] : v[a];
            }
            for (a = 0; a < S * D; ++a) {
                kq[st][a] = vt[a];
            }
            accel(qt, vt, dist2, kv[st]);
        }
        for (a = 0; a < S * D; ++a) {
            q[a] += h / 6.0 * (kq[0][a] + 2.0 * kq[1][a] + 2.0 * kq[2][a] + kq[3][a]);
            v[a] += h / 6.0 * (kv[0][a] + 2.0 * kv[1][a] + 2.0 * kv[2][a] + kv[3][a]);
        }
        if (k % stride == 0) {
            for (a = 0; a < S * D; ++a) {
                traj[(k / stride) * S * D + a] = q[a];
            }
        }
    }
    return 0;
}
