"""C source of the fused CPU step (see :mod:`.fused`): one Runge-Kutta stage in two passes over the grid.

Pass 1 (``rr_derivs``) writes the left and right upwind derivatives of every axis; pass 2 (``rr_update``)
turns them into the Lax-Friedrichs Hamiltonian, the forward-Euler step, the stage's convex combination
and, on the last stage, ``min(V, l)`` and the step's largest rise and change of V. The formulas are those
of :mod:`.derivatives`, :mod:`.dissipation`, :func:`robustreach.hamiltonian.hamiltonian_value` and
:mod:`.time_integration`, in the same order of operations (float32 or float64; differences are scaled by
``1 / dx`` instead of divided), so the two paths agree to rounding; ``tests/test_grid.py`` checks every
scheme, integrator, dissipation and boundary against torch.

Work is split by the coordinate along axis 0, so threads can share one stage (``c0_begin, c0_end``).
``REAL`` and ``SFX`` are substituted to build a float and a double version of each function.
"""

HEADER = r"""
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#define MAXD 16
#define TB 256
/* I: ndim, m, scheme, bc (0 linear, 1 constant, 2 away), tube, local_alpha, shape[n], periodic[n], f1_nz[n], d1_nz[n],
      f2_nz[n*m], d2_nz[n*m].  D: b, h, inv_dx[n], u_lo[m], u_hi[m], alpha[n].
   P: w, v0, out, pm, pp, f1, f2, D1, D2, alpha_local, l (l non-NULL on the last stage only). */
typedef struct { int64_t n, m, scheme, cbc, tube, local, N; int64_t shape[MAXD], stride[MAXD], per[MAXD];
                 const int64_t *f1nz, *d1nz, *f2nz, *d2nz; } layout_t;

static void read_layout(const int64_t* I, layout_t* L) {
    L->n = I[0]; L->m = I[1]; L->scheme = I[2]; L->cbc = I[3]; L->tube = I[4]; L->local = I[5];
    const int64_t* p = I + 6;
    for (int64_t i = 0; i < L->n; i++) L->shape[i] = p[i];
    p += L->n;
    for (int64_t i = 0; i < L->n; i++) L->per[i] = p[i];
    p += L->n;
    L->f1nz = p; p += L->n;
    L->d1nz = p; p += L->n;
    L->f2nz = p; p += L->n * L->m;
    L->d2nz = p;
    L->N = 1;
    for (int64_t i = L->n - 1; i >= 0; i--) { L->stride[i] = L->N; L->N *= L->shape[i]; }
}

/* Ghost half-widths and the difference offsets of each scheme's left stencil (derivatives.SCHEMES). */
static const int GHOST[5] = {1, 2, 3, 2, 3};   /* first_order, eno2, eno3, weno3, weno5 */

/* Half-node j (difference phi[j+1] - phi[j]) of an axis of N nodes -> the nodes it differences, its
   factor and its ghost side: periodic wraps; otherwise the edge difference is repeated (bc 0, linear, and
   bc 2, away from zero, which then signs it: side -1 below the axis, +1 above), constant (bc 1) gives 0. */
static void map_diff(int64_t j, int64_t N, int64_t periodic, int64_t bc, int64_t* a, int64_t* b, int* keep,
                     int* side) {
    *keep = 1; *side = 0;
    if (periodic) { *a = ((j % N) + N) % N; *b = (*a + 1) % N; return; }
    if (j < 0) { j = 0; *keep = bc != 1; *side = bc == 2 ? -1 : 0; }
    else if (j > N - 2) { j = N - 2; *keep = bc != 1; *side = bc == 2 ? 1 : 0; }
    *a = j; *b = j + 1;
}
"""

BODY = r"""
static inline REAL smaller_SFX(REAL a, REAL b) { return ABSR(a) <= ABSR(b) ? a : b; }

static inline REAL eno2_SFX(REAL v1, REAL v2, REAL v3) {
    return v2 + (REAL)0.5 * smaller_SFX(v2 - v1, v3 - v2);
}
static inline REAL eno3_SFX(REAL v1, REAL v2, REAL v3, REAL v4, REAL v5) {
    REAL a = v3 - v2, b = v4 - v3;
    int left = ABSR(a) <= ABSR(b);
    REAL second = (REAL)0.5 * (left ? a : b);
    REAL mid = b - a;
    REAL third = (left ? 2 * smaller_SFX(a - (v2 - v1), mid) : -smaller_SFX(mid, (v5 - v4) - b)) / (REAL)6.0;
    return v3 + second + third;
}
static inline REAL weno3_SFX(REAL v1, REAL v2, REAL v3) {
    const REAL eps = (REAL)1e-6;
    REAL q1 = (v2 - v1) * (v2 - v1) + eps, q2 = (v3 - v2) * (v3 - v2) + eps;
    REAL a1 = (REAL)(1.0 / 3.0) / (q1 * q1), a2 = (REAL)(2.0 / 3.0) / (q2 * q2);
    return (a1 * ((REAL)1.5 * v2 - (REAL)0.5 * v1) + a2 * ((REAL)0.5 * (v2 + v3))) / (a1 + a2);
}
static inline REAL weno5_SFX(REAL v1, REAL v2, REAL v3, REAL v4, REAL v5) {
    const REAL eps = (REAL)1e-6, c = (REAL)(13.0 / 12.0), q = (REAL)0.25;
    REAL t1 = v1 - 2 * v2 + v3, u1 = v1 - 4 * v2 + 3 * v3;
    REAL t2 = v2 - 2 * v3 + v4, u2 = v2 - v4;
    REAL t3 = v3 - 2 * v4 + v5, u3 = 3 * v3 - 4 * v4 + v5;
    REAL s1 = c * (t1 * t1) + q * (u1 * u1) + eps, s2 = c * (t2 * t2) + q * (u2 * u2) + eps;
    REAL s3 = c * (t3 * t3) + q * (u3 * u3) + eps;
    REAL a1 = (REAL)0.1 / (s1 * s1), a2 = (REAL)0.6 / (s2 * s2), a3 = (REAL)0.3 / (s3 * s3);
    REAL p1 = 2 * v1 - 7 * v2 + 11 * v3, p2 = -v2 + 5 * v3 + 2 * v4, p3 = 2 * v3 + 5 * v4 - v5;
    return (a1 * p1 + a2 * p2 + a3 * p3) / (6 * (a1 + a2 + a3));
}

/* A ghost difference away from zero (derivatives.padded_differences, boundary "away"): |edge difference|
   with the sign that moves the ghosts away from zero: -sign(V_0) below the axis, sign(V_{N-1}) above. */
static inline REAL away_SFX(REAL d, REAL edge, int side) {
    REAL mag = ABSR(d), s = edge > 0 ? (REAL)1 : edge < 0 ? (REAL)-1 : (REAL)0;
    return side < 0 ? -s * mag : s * mag;
}

@STENCILS@
/* len points p, p + step, ... all at coordinate c of axis i: mapped (edge) or plain (interior) stencil. */
static void run_SFX(const layout_t* L, int64_t i, int64_t c, int interior, int64_t p, int64_t len, int64_t step,
                    const REAL* w, double inv_dx, REAL* pm, REAL* pp) {
    int64_t g = GHOST[L->scheme], N = L->shape[i], s = L->stride[i];
    int64_t A[6] = {0, 0, 0, 0, 0, 0}, B[6] = {0, 0, 0, 0, 0, 0};
    REAL f[6] = {0, 0, 0, 0, 0, 0};
    int M[6] = {0, 0, 0, 0, 0, 0}, signed_ghosts = 0;
    for (int64_t k = 0; k < 2 * g; k++) {
        int64_t a = c - g + k, b = a + 1; int keep = 1, side = 0;
        if (!interior) map_diff(c - g + k, N, L->per[i], L->cbc, &a, &b, &keep, &side);
        A[k] = (a - c) * s; B[k] = (b - c) * s; f[k] = keep ? (REAL)inv_dx : (REAL)0; M[k] = side;
        signed_ghosts |= side != 0;
    }
    if (signed_ghosts) stencila_SFX(L->scheme, w + p, len, step, A, B, f, M, pm + p, pp + p);
    else if (step == 1) stencil1_SFX(L->scheme, w + p, len, 1, A, B, f, M, pm + p, pp + p);
    else stencils_SFX(L->scheme, w + p, len, step, A, B, f, M, pm + p, pp + p);
}

int rr_derivs_SFX(const int64_t* I, const double* D, void* const* P, int64_t c0_begin, int64_t c0_end) {
    layout_t L; read_layout(I, &L);
    const REAL* w = (const REAL*)P[0];
    REAL *pm = (REAL*)P[3], *pp = (REAL*)P[4];
    const double* inv_dx = D + 2;
    int64_t n = L.n, g = GHOST[L.scheme], last = n - 1;
    /* The points of this call: the slabs c0 in [c0_begin, c0_end) of axis 0 (a 1-D grid: all of it). */
    int64_t s0 = L.stride[0], lo = n > 1 ? c0_begin * s0 : 0, hi = n > 1 ? c0_end * s0 : L.N;
    for (int64_t i = 0; i < n; i++) {
        REAL *pmi = pm + i * L.N, *ppi = pp + i * L.N;
        int64_t N = L.shape[i], s = L.stride[i], line = N * s;
        if (i == last && n > 1) {
            /* Rows along the last axis are short: one plain stencil over the whole range (reading across
               row ends, inside the array), then the g edge points at each row's ends are redone mapped. */
            int64_t a = lo > g ? lo : g, b = hi < L.N - g ? hi : L.N - g;
            if (b > a) run_SFX(&L, i, g, 1, a, b - a, 1, w, inv_dx[i], pmi, ppi);
            for (int64_t c = 0; c < N; c++)  /* edge coordinate c of every row: one run with stride N */
                if (c < g || c > N - 1 - g) run_SFX(&L, i, c, 0, lo + c, (hi - lo) / N, N, w, inv_dx[i], pmi, ppi);
            continue;
        }
        /* Lines along axis i: interior coordinates in one plain run, edge coordinates as mapped blocks. */
        int64_t first = i == 0 ? 0 : lo, stop = i == 0 ? line : hi;
        for (int64_t base = first; base < stop; base += line) {
            int64_t c_lo = i == 0 ? c0_begin : 0, c_hi = i == 0 ? c0_end : N;
            if (n == 1) { c_lo = 0; c_hi = N; }
            int64_t in_lo = c_lo > g ? c_lo : g, in_hi = c_hi < N - g ? c_hi : N - g;
            if (in_hi > in_lo)
                run_SFX(&L, i, in_lo, 1, base + in_lo * s, (in_hi - in_lo) * s, 1, w, inv_dx[i], pmi, ppi);
            for (int64_t c = c_lo; c < c_hi; c++)
                if (c < g || c > N - 1 - g) run_SFX(&L, i, c, 0, base + c * s, s, 1, w, inv_dx[i], pmi, ppi);
        }
    }
    return 0;
}

int rr_update_SFX(const int64_t* I, const double* D, void* const* P, int64_t c0_begin, int64_t c0_end, double* diag) {
    layout_t L; read_layout(I, &L);
    int64_t n = L.n, m = L.m, N = L.N;
    const REAL *w = (const REAL*)P[0], *v0 = (const REAL*)P[1];
    REAL* restrict out = (REAL*)P[2];
    const REAL *pm = (const REAL*)P[3], *pp = (const REAL*)P[4], *f1 = (const REAL*)P[5], *f2 = (const REAL*)P[6];
    const REAL *D1 = (const REAL*)P[7], *D2 = (const REAL*)P[8], *al = (const REAL*)P[9], *lv = (const REAL*)P[10];
    const REAL b = (REAL)D[0], h = (REAL)D[1], half = (REAL)0.5;
    const double *ulo = D + 2 + n, *uhi = D + 2 + n + m, *ag = D + 2 + n + 2 * m;
    int64_t s0 = n > 1 ? L.stride[0] : N;
    int64_t begin = n > 1 ? c0_begin * s0 : 0, end = n > 1 ? c0_end * s0 : N;
    double rise = -INFINITY, change = 0.0;
    REAL pa[MAXD][TB], S1[TB], S2[TB], S3[TB], A[TB], S[TB], lf[TB];
    for (int64_t t0 = begin; t0 < end; t0 += TB) {
        int64_t len = end - t0 < TB ? end - t0 : TB;
        for (int64_t i = 0; i < n; i++)
            for (int64_t t = 0; t < len; t++) pa[i][t] = half * (pm[i * N + t0 + t] + pp[i * N + t0 + t]);
        for (int64_t t = 0; t < len; t++) { S1[t] = 0; S2[t] = 0; S3[t] = 0; lf[t] = 0; }
        for (int64_t i = 0; i < n; i++) {
            if (L.f1nz[i]) { const REAL* f = f1 + i * N + t0; for (int64_t t = 0; t < len; t++) S1[t] += pa[i][t] * f[t]; }
            if (L.d1nz[i]) { const REAL* f = D1 + i * N + t0; for (int64_t t = 0; t < len; t++) S2[t] += ABSR(pa[i][t]) * f[t]; }
        }
        for (int64_t j = 0; j < m; j++) {
            for (int64_t t = 0; t < len; t++) { A[t] = 0; S[t] = 0; }
            for (int64_t i = 0; i < n; i++) {
                if (L.f2nz[i * m + j]) { const REAL* f = f2 + (i * m + j) * N + t0; for (int64_t t = 0; t < len; t++) A[t] += pa[i][t] * f[t]; }
                if (L.d2nz[i * m + j]) { const REAL* f = D2 + (i * m + j) * N + t0; for (int64_t t = 0; t < len; t++) S[t] += ABSR(pa[i][t]) * f[t]; }
            }
            const REAL lo = (REAL)ulo[j], hi = (REAL)uhi[j];
            for (int64_t t = 0; t < len; t++) {
                REAL x = hi * (A[t] - S[t]), y = lo * (A[t] + S[t]);
                REAL best = x > y ? x : y;
                S3[t] += best > 0 ? best : 0;
            }
        }
        for (int64_t i = 0; i < n; i++) {
            const REAL *l_ = pm + i * N + t0, *r_ = pp + i * N + t0;
            if (L.local) { const REAL* a = al + i * N + t0; for (int64_t t = 0; t < len; t++) lf[t] += a[t] * (r_[t] - l_[t]); }
            else { const REAL a = (REAL)ag[i]; for (int64_t t = 0; t < len; t++) lf[t] += a * (r_[t] - l_[t]); }
        }
        /* The Euler step and the stage's combination, one loop per case (torch.lerp's two branches). */
        const REAL lb = (REAL)1 - b, zero = (REAL)0;
        const REAL *wt = w + t0, *vt = v0 + t0;
        REAL* restrict ot = out + t0;
        for (int64_t t = 0; t < len; t++) {
            REAL hhat = (S1[t] - S2[t] + S3[t]) + half * lf[t];
            lf[t] = L.tube ? (hhat > zero ? zero : hhat) : hhat;
        }
        if (b == (REAL)1) for (int64_t t = 0; t < len; t++) ot[t] = wt[t] + h * lf[t];
        else if (b < half) for (int64_t t = 0; t < len; t++) { REAL e = wt[t] + h * lf[t]; ot[t] = vt[t] + b * (e - vt[t]); }
        else for (int64_t t = 0; t < len; t++) { REAL e = wt[t] + h * lf[t]; ot[t] = e - (e - vt[t]) * lb; }
        if (lv) {  /* the last stage: V <= l, and the step's largest rise and change */
            const REAL* lt = lv + t0;
            for (int64_t t = 0; t < len; t++) ot[t] = ot[t] < lt[t] ? ot[t] : lt[t];
            for (int64_t t = 0; t < len; t++) {
                double dv = (double)ot[t] - (double)vt[t];
                if (dv > rise) rise = dv;
                if (fabs(dv) > change) change = fabs(dv);
            }
        }
    }
    if (diag) { diag[0] = rise; diag[1] = change; }
    return 0;
}
"""


STENCIL = r"""/* Left and right derivatives at the len points @IX@ of w: the difference at half-node i - g + k of
   point q is f[k] * (w[q + B[k]] - w[q + A[k]]); left uses k = o + g, right the mirror k = g - o - 1
   (derivatives._stencils). Interior points have A[k] = (k - g) s, B[k] = A[k] + s, f[k] = 1 / dx; edge
   points get theirs from map_diff (wrap, repeated edge difference, or zero). Written three times: for
   step == 1 (contiguous: vectorises plainly), any step (the edge nodes of the last axis), and any step
   with ghost differences signed away from zero (M[k] = -1 / +1: the edge node is a[k] / b[k]). */
static void @NAME@_SFX(int64_t scheme, const REAL* w, int64_t len, int64_t step, const int64_t* A,
                        const int64_t* B, const REAL* f, const int* M, REAL* restrict left, REAL* restrict right) {
    const int64_t a0 = A[0], a1 = A[1], a2 = A[2], a3 = A[3], a4 = A[4], a5 = A[5];
    const int64_t b0 = B[0], b1 = B[1], b2 = B[2], b3 = B[3], b4 = B[4], b5 = B[5];
    const REAL f0 = f[0], f1 = f[1], f2 = f[2], f3 = f[3], f4 = f[4], f5 = f[5];
    const int m0 = M[0], m1 = M[1], m2 = M[2], m3 = M[3], m4 = M[4], m5 = M[5];
    #define PLAIN(k) (f##k * (w[@IX@ + b##k] - w[@IX@ + a##k]))
    #define DIFF(k) @DIFF@
    switch (scheme) {
    case 0: for (int64_t t = 0; t < len; t++) { left[@IX@] = DIFF(0); right[@IX@] = DIFF(1); } break;
    case 1: for (int64_t t = 0; t < len; t++) {
                REAL d0 = DIFF(0), d1 = DIFF(1), d2 = DIFF(2), d3 = DIFF(3);
                left[@IX@] = eno2_SFX(d0, d1, d2); right[@IX@] = eno2_SFX(d3, d2, d1); } break;
    case 2: for (int64_t t = 0; t < len; t++) {
                REAL d0 = DIFF(0), d1 = DIFF(1), d2 = DIFF(2), d3 = DIFF(3), d4 = DIFF(4), d5 = DIFF(5);
                left[@IX@] = eno3_SFX(d0, d1, d2, d3, d4); right[@IX@] = eno3_SFX(d5, d4, d3, d2, d1); } break;
    case 3: for (int64_t t = 0; t < len; t++) {
                REAL d0 = DIFF(0), d1 = DIFF(1), d2 = DIFF(2), d3 = DIFF(3);
                left[@IX@] = weno3_SFX(d0, d1, d2); right[@IX@] = weno3_SFX(d3, d2, d1); } break;
    default: for (int64_t t = 0; t < len; t++) {
                REAL d0 = DIFF(0), d1 = DIFF(1), d2 = DIFF(2), d3 = DIFF(3), d4 = DIFF(4), d5 = DIFF(5);
                left[@IX@] = weno5_SFX(d0, d1, d2, d3, d4); right[@IX@] = weno5_SFX(d5, d4, d3, d2, d1); } break;
    }
    #undef DIFF
    #undef PLAIN
    (void)step; (void)m0; (void)m1; (void)m2; (void)m3; (void)m4; (void)m5;
}

"""


def source(dtype: str = "float32") -> str:
    """The C translation unit for one precision (``float32`` or ``float64``): the header, then the
    functions with ``REAL`` and their suffix filled in (``rr_derivs_f32`` ...)."""
    real, suffix, absr = {"float32": ("float", "_f32", "fabsf("), "float64": ("double", "_f64", "fabs(")}[dtype]
    plain = "PLAIN(k)"
    away = "(m##k ? away_SFX(PLAIN(k), w[@IX@ + (m##k < 0 ? a##k : b##k)], m##k) : PLAIN(k))"
    stencils = "".join(STENCIL.replace("@DIFF@", diff).replace("@NAME@", name).replace("@IX@", ix)
                       for name, ix, diff in (("stencil1", "t", plain), ("stencils", "t * step", plain),
                                              ("stencila", "t * step", away)))
    body = BODY.replace("@STENCILS@", stencils)
    return HEADER + body.replace("ABSR(", absr).replace("REAL", real).replace("_SFX", suffix)
