/* Compiled form of hasta_ctrl.events.first_crossing (same algorithm, one run at a time).
 *
 * g(s) = c0 + c1 s + c2 s^2 + Re sum_i a_i exp(lam_i s), Re lam_i <= 0. From an iterate s the
 * march steps by the largest h for which one of two quadratic lower bounds provably keeps the
 * sign of g:  Taylor  g(s + h) >= g + g' h - M h^2 / 2,  M = 2|c2| + sum |a_i||lam_i|^2 e^{Re lam_i s}
 * and envelope  g(s + h) >= poly(s + h) - sum |a_i| e^{Re lam_i s}  (mirrored for g < 0).
 * Two refinements over the NumPy version, which cost little here: near a root the root of the
 * quadratic Taylor model (exact g'') is accepted once its certified error is below time_tol, and
 * a crossing in the unwanted direction is jumped over once it is certified unique.
 * See events.py for the full statement; the two implementations are tested against each other.
 *
 * Loaded with ctypes; the module init only makes the file importable as an extension.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <complex.h>
#include <math.h>

#define NUDGE_S 1e-10
#define MAXM 16 /* most modes per functional (MAX_MODES in _compiled.py; the hopper has 1 or 2) */

static double first_positive_root(double alpha, double beta, double q0) {
    /* first h > 0 with alpha h^2 + beta h + q0 = 0 given q0 > 0 (inf if none) */
    double disc = beta * beta - 4.0 * alpha * q0;
    double sqd = sqrt(disc > 0.0 ? disc : 0.0);
    if (beta < 0.0) return disc >= 0.0 ? 2.0 * q0 / (sqd - beta) : INFINITY;
    return alpha < 0.0 ? (beta + sqd) / (-2.0 * alpha) : INFINITY;
}

static double sign(double x) { return (x > 0.0) - (x < 0.0); }

/* One run: first crossing of g in `direction` in (s0, smax]. Returns 1 (found, *root set),
 * 0 (none before smax) or -1 (max_iter reached: a tangency to within rounding). */
static int march(const double *c, const double complex *ak, const double complex *lk, long m,
                 double s0, double smax, int direction, double time_tol, long max_iter,
                 double *root, int fast) {
    /* fast: a real mode skips cos(0) = 1 and sin(0) = 0 (the same numbers; robot kernels) */
    const double c0 = c[0], c1 = c[1], c2 = c[2];
    double s = s0, s_prev = s0, prev_sgn = 0.0;
    double abs_a[MAXM], l2[MAXM], l3[MAXM];
    for (long i = 0; i < m; ++i) {
        abs_a[i] = cabs(ak[i]);
        l2[i] = creal(lk[i]) * creal(lk[i]) + cimag(lk[i]) * cimag(lk[i]);
        l3[i] = l2[i] * sqrt(l2[i]);
    }
    for (long it = 0; it < max_iter; ++it) {
        double poly0 = c0 + s * (c1 + s * c2), poly1 = c1 + 2.0 * c2 * s;
        double G = poly0, G1 = poly1, G2 = 2.0 * c2;
        double M = 2.0 * fabs(c2), M3 = 0.0, Bsum = 0.0;
        for (long i = 0; i < m; ++i) {
            double sigma = creal(lk[i]), omega = cimag(lk[i]);
            double E = exp(sigma * s);
            double complex ae = fast && omega == 0.0
                                    ? ak[i] * E
                                    : ak[i] * E * (cos(omega * s) + I * sin(omega * s));
            double complex ael = ae * lk[i];
            G += creal(ae);
            G1 += creal(ael);
            G2 += creal(ael * lk[i]);
            double B = abs_a[i] * E;
            Bsum += B;
            M += B * l2[i];
            M3 += B * l3[i];
        }
        double sgn = sign(G), Gn = sgn * G, G1n = sgn * G1;
        double sq = sqrt(G1n * G1n + 2.0 * M * Gn);
        double step = G1n > 0.0 ? (G1n + sq) / M : 2.0 * Gn / (sq - G1n);
        if (isnan(step)) step = INFINITY;
        double q0 = sgn * poly0 - Bsum;
        if (q0 > 0.0) {
            double h0 = first_positive_root(sgn * c2, sgn * poly1, q0);
            if (h0 > step) step = h0;
        }
        int exact_zero = G == 0.0;
        /* Approaching a root: g' keeps half its size over [s, s + 2 h_N] when
         * 4 M h_N <= |g'| and g changes sign there, so one root lies in it; the root h_q
         * of the quadratic Taylor model is within M3 h_q^3 / (3 |g'|) of it. A root in the
         * unwanted direction is jumped over to s + 2 h_N. */
        double h_newton = G1n < 0.0 ? Gn / -G1n : INFINITY;
        int monotone = G1n < 0.0 && 4.0 * M * h_newton <= -G1n;
        double h_quad = 0.0;
        int quad_ok = 0;
        if (monotone) {
            double d = G1 * G1 - 2.0 * G * G2;
            h_quad = -2.0 * G / (G1 + sign(G1) * sqrt(d > 0.0 ? d : 0.0));
            quad_ok = M3 * fabs(h_quad) * h_quad * h_quad <= 3.0 * time_tol * -G1n;
        }
        int crossed = prev_sgn != 0.0 && sgn != prev_sgn && !exact_zero;
        int converged = G1n < 0.0 && M * step * step <= 2.0 * time_tol * -G1n;
        int at_root = exact_zero || converged || crossed || quad_ok;
        double r = exact_zero ? s : (quad_ok && !converged ? s + h_quad : s + step);
        double crossing_dir = exact_zero ? sign(G1) : -sgn;
        if (crossed) {
            r = s - G / G1;
            if (r < s_prev) r = s_prev;
            if (r > s) r = s;
            crossing_dir = -prev_sgn;
        }
        if (at_root && crossing_dir == (double)direction && r <= smax) {
            *root = r;
            return 1;
        }
        int jump = monotone && !at_root && -sgn != (double)direction;
        double s_next = at_root ? r + NUDGE_S : (jump ? s + 2.0 * h_newton : s + step);
        if (s_next > smax) return 0;
        s_prev = s;
        prev_sgn = (at_root || jump) ? 0.0 : sgn;
        s = s_next;
    }
    return -1;
}

void hasta_first_crossing(long n, long m, const double *c, const double complex *a,
                          const double complex *lam, const double *s0, const double *smax,
                          int direction, double time_tol, long max_iter, double *root,
                          unsigned char *found, unsigned char *stuck) {
    for (long k = 0; k < n; ++k) {
        double r = NAN;
        int st = march(c + 3 * k, a + k * m, lam + k * m, m, s0[k], smax[k], direction,
                       time_tol, max_iter, &r, 0);
        root[k] = st == 1 ? r : NAN;
        found[k] = st == 1;
        stuck[k] = st == -1;
    }
}

static double value(const double *c, const double complex *ak, const double complex *lk, long m,
                    double s) {
    double g = c[0] + s * (c[1] + s * c[2]);
    for (long i = 0; i < m; ++i) g += creal(ak[i] * cexp(lk[i] * s));
    return g;
}

/* Maximum of one run's position functional over [0, T]: its endpoints and its value at every
 * downward zero of the velocity functional (same modes). Returns 1 if a search got stuck. */
static int maximum_one(const double *pck, const double complex *pak, const double *vck,
                       const double complex *vak, const double complex *lk, long m, double T,
                       double time_tol, long max_iter, double *best, int fast) {
    double b = value(pck, pak, lk, m, 0.0), end = value(pck, pak, lk, m, T);
    double s = 0.0, r = NAN;
    int stuck = 0;
    if (end > b) b = end;
    for (;;) {
        int st = march(vck, vak, lk, m, s, T, -1, time_tol, max_iter, &r, fast);
        if (st != 1) {
            stuck = st == -1;
            break;
        }
        double v = value(pck, pak, lk, m, r);
        if (v > b) b = v;
        s = r + NUDGE_S;
    }
    *best = b;
    return stuck;
}

/* Maximum of a position functional over [0, T] per run, as events.maximum_on_interval. */
void hasta_maximum(long n, long m, const double *pc, const double complex *pa, const double *vc,
                   const double complex *va, const double complex *lam, const double *T,
                   double time_tol, long max_iter, double *best, unsigned char *stuck) {
    for (long k = 0; k < n; ++k) {
        stuck[k] = (unsigned char)maximum_one(pc + 3 * k, pa + k * m, vc + 3 * k, va + k * m,
                                              lam + k * m, m, T[k], time_tol, max_iter, best + k,
                                              0);
    }
}

/* int_0^T (Re sum_i a_i e^{lam_i s})^2 ds per run, from (Re x)^2 = (Re x^2 + |x|^2) / 2 and
 * int_0^T e^{mu s} ds = (e^{mu T} - 1) / mu (series where |mu T| < 1e-5), as modal.py. */
static double complex phi(double complex mu, double complex growth, double T) {
    double complex x = mu * T;
    double x2 = creal(x) * creal(x) + cimag(x) * cimag(x);
    if (x2 < 1e-10) return T * (1.0 + x / 2.0 + x * x / 6.0 + x * x * x / 24.0);
    return (growth - 1.0) * conj(mu) / (creal(mu) * creal(mu) + cimag(mu) * cimag(mu));
}

static double square_integral_one(const double complex *ak, const double complex *lk, long m,
                                  double t) {
    double complex e[MAXM];
    double total = 0.0;
    for (long i = 0; i < m && i < MAXM; ++i) e[i] = cexp(lk[i] * t);
    /* both terms are symmetric in (i, j) in their real parts: sum i <= j, doubling i < j */
    for (long i = 0; i < m; ++i) {
        for (long j = i; j < m; ++j) {
            double complex same = ak[i] * ak[j] * phi(lk[i] + lk[j], e[i] * e[j], t);
            double complex cross =
                ak[i] * conj(ak[j]) * phi(lk[i] + conj(lk[j]), e[i] * conj(e[j]), t);
            total += (i == j ? 1.0 : 2.0) * (creal(same) + creal(cross));
        }
    }
    return 0.5 * total;
}

void hasta_square_integral(long n, long m, const double complex *a, const double complex *lam,
                           const double *T, double *out) {
    for (long k = 0; k < n; ++k) out[k] = square_integral_one(a + k * m, lam + k * m, m, T[k]);
}

/* ---- The robot physics (hasta_ctrl/sim/robot.py): one phase per run, fused ----------------
 * A phase has NS = 6 states, z_j(s) = P_j0 + P_j1 s + P_j2 s^2 + Re sum_i C_ji e^{lam_i s}.
 * Functionals w . z are formed state by state in order and their modes with an exactly zero
 * coefficient are dropped before the searches (an exact zero term changes no sum), so the
 * numbers are those of the per-functional kernels above. */
#define NS 6

/* The flight phase's coordinates y = T z (centre of mass and leg oscillator) and its polynomial
 * part: rows 1, 2 of P = T^-1 Y (the parabola of the centre of mass, the oscillator's
 * equilibrium); shared by the robot kernels and the hop kernel (the same numbers). */
static void flight_coords(const double *T, const double *z, double *y) {
    for (long r = 0; r < 4; ++r) {
        y[r] = T[4 * r] * z[0];
        for (long j = 1; j < 4; ++j) y[r] = y[r] + T[4 * r + j] * z[j];
    }
}

static void flight_poly(const double *Ti, const double *y, const double *qe, double a_cm,
                        double *P) {
    double Y[4][3] = {{y[0], y[1], 0.5 * a_cm}, {y[1], a_cm, 0.0}, {qe[0], 0.0, 0.0},
                      {qe[1], 0.0, 0.0}};
    for (long r = 0; r < 4; ++r)
        for (long q = 1; q < 3; ++q) {
            double acc = Ti[4 * r] * Y[0][q];
            for (long j = 1; j < 4; ++j) acc = acc + Ti[4 * r + j] * Y[j][q];
            P[3 * r + q] = acc;
        }
}

static long form(const double *P, const double complex *C, const double complex *lk, long m,
                 const double *w, double *c, double complex *a, double complex *ac,
                 double complex *lc) {
    /* c = sum_j w_j P_j, a = sum_j w_j C_j (full), then the non-zero modes (ac, lc) */
    int first = 1;
    c[0] = c[1] = c[2] = 0.0;
    for (long i = 0; i < m; ++i) a[i] = 0.0;
    for (long j = 0; j < NS; ++j) {
        double wj = w[j];
        if (wj == 0.0) continue;
        for (long q = 0; q < 3; ++q) c[q] = first ? P[3 * j + q] * wj : c[q] + P[3 * j + q] * wj;
        for (long i = 0; i < m; ++i) a[i] = first ? C[j * m + i] * wj : a[i] + C[j * m + i] * wj;
        first = 0;
    }
    long k = 0;
    for (long i = 0; i < m; ++i)
        if (a[i] != 0.0) {
            ac[k] = a[i];
            lc[k] = lk[i];
            ++k;
        }
    return k;
}

/* codes: 0 fine, 1 closed form does not reproduce its start, 2 separation undecidable,
 * 3 toe at or below the plate at a free-phase start, 4 contact search stuck */
void hasta_robot_plan(long n, long m, const double *P, const double complex *C,
                      const double complex *lam, const double *z0, const double *w,
                      const double *w0, const signed char *sep, const unsigned char *contact,
                      const double *smax, double time_tol, long max_iter, double *gc,
                      double complex *ga, double *s0, double *s_event, unsigned char *found,
                      unsigned char *code) {
    double complex ac[MAXM], lc[MAXM];
    for (long k = 0; k < n; ++k) {
        const double *Pk = P + k * NS * 3, *zk = z0 + k * NS;
        const double complex *Ck = C + k * NS * m, *lk = lam + k * m;
        double *c = gc + 3 * k;
        double complex *a = ga + k * m;
        unsigned char cd = 0;
        for (long j = 0; j < NS; ++j) {
            double re = 0.0;
            for (long i = 0; i < m; ++i) re += creal(Ck[j * m + i]);
            double err = fabs(Pk[3 * j] + re - zk[j]);
            if (!(err <= 1e-9 + 1e-12 * fabs(zk[j]))) cd = 1;
        }
        long mc = form(Pk, Ck, lk, m, w + k * NS, c, a, ac, lc);
        c[0] += w0[k];
        double modal = 0.0;
        for (long i = 0; i < m; ++i) modal += creal(a[i]);
        double g0 = c[0] + 0.0 * (c[1] + 0.0 * c[2]) + modal;
        double start = 0.0;
        if (!contact[k] && sep[k] > 0) {
            double d0 = c[0], d1 = c[1], d2 = 2.0 * c[2], d3 = 0.0, M3 = 0.0, M4 = 0.0;
            double s0r = 0.0, s1r = 0.0, s2r = 0.0;
            for (long i = 0; i < m; ++i) {
                double complex l2 = lk[i] * lk[i];
                s0r += creal(a[i]);
                s1r += creal(a[i] * lk[i]);
                s2r += creal(a[i] * l2);
                d3 += creal(a[i] * l2 * lk[i]);
                double al = cabs(a[i]), ll = cabs(lk[i]);
                M3 += al * (ll * ll * ll);
                M4 += al * (ll * ll * ll * ll);
            }
            d0 += s0r;
            d1 += s1r;
            d2 += s2r;
            int order = sep[k];
            double dk = order == 3 ? d3 : d2, M = order == 3 ? M4 : M3;
            double fact = order == 3 ? 6.0 : 2.0;
            double h = M > 0.0 ? (order + 1) * dk / (2.0 * M) : INFINITY;
            if (h > smax[k]) h = smax[k];
            double hk = order == 3 ? h * h * h : h * h;
            double main = dk * hk / (2.0 * fact);
            double n0 = d0 < 0.0 ? -d0 : 0.0, n1 = d1 < 0.0 ? -d1 : 0.0;
            double n2 = d2 < 0.0 ? -d2 : 0.0; /* only the negative parts can spoil the bound */
            double noise = n0 + n1 * h + (order == 3 ? 0.5 * n2 * h * h : 0.0);
            int ok = dk > 0.0 && isfinite(h) && main > noise;
            if (ok)
                start = h;
            else if (!cd)
                cd = 2;
        }
        if (!contact[k] && sep[k] == 0 && !(g0 > 0.0) && !cd) cd = 3;
        s0[k] = start;
        s_event[k] = NAN;
        found[k] = 0;
        if (!cd) {
            if (contact[k] && !(g0 > 0.0)) { /* no force left: the contact ends at once */
                s_event[k] = 0.0;
                found[k] = 1;
            } else {
                double r = NAN;
                int st = march(c, ac, lc, mc, start, smax[k], -1, time_tol, max_iter, &r, 1);
                if (st == -1)
                    cd = 4;
                else if (st == 1) {
                    s_event[k] = r;
                    found[k] = 1;
                }
            }
        }
        code[k] = cd;
    }
}

/* End the phases after T: the end state, the maximum of x_b (and of x_t where toe[k]), and the
 * integrals of the squared leg and plate rates (w . z, modal parts) times their dampings. */
void hasta_robot_finish(long n, long m, const double *P, const double complex *C,
                        const double complex *lam, const double *T, const unsigned char *toe,
                        const double *lw, const double *pw, const double *dl, const double *dg,
                        double time_tol, long max_iter, double *z_end, double *xb_max,
                        double *xt_max, double *e_leg, double *e_plate, unsigned char *stuck) {
    double complex e[MAXM], pa[MAXM], va[MAXM], lc[MAXM], a[MAXM], ac[MAXM], lc2[MAXM];
    double c[3];
    for (long k = 0; k < n; ++k) {
        const double *Pk = P + k * NS * 3;
        const double complex *Ck = C + k * NS * m, *lk = lam + k * m;
        double t = T[k];
        for (long i = 0; i < m; ++i) e[i] = cexp(lk[i] * t);
        for (long j = 0; j < NS; ++j) {
            double complex modal = 0.0;
            for (long i = 0; i < m; ++i) modal = i ? modal + Ck[j * m + i] * e[i] : Ck[j * m] * e[0];
            z_end[k * NS + j] = Pk[3 * j] + t * (Pk[3 * j + 1] + t * Pk[3 * j + 2]) + creal(modal);
        }
        unsigned char st = 0;
        for (int row = 0; row < (toe[k] ? 2 : 1); ++row) {
            long jp = row ? 2 : 0, jv = jp + 1, q = 0;
            for (long i = 0; i < m; ++i)
                if (Ck[jp * m + i] != 0.0 || Ck[jv * m + i] != 0.0) {
                    pa[q] = Ck[jp * m + i];
                    va[q] = Ck[jv * m + i];
                    lc[q] = lk[i];
                    ++q;
                }
            double best = NAN;
            st |= (unsigned char)maximum_one(Pk + 3 * jp, pa, Pk + 3 * jv, va, lc, q, t,
                                             time_tol, max_iter, &best, 1);
            if (row)
                xt_max[k] = best;
            else
                xb_max[k] = best;
        }
        if (!toe[k]) xt_max[k] = NAN;
        long q = form(Pk, Ck, lk, m, lw + k * NS, c, a, ac, lc2);
        e_leg[k] = dl[k] * square_integral_one(ac, lc2, q, t);
        q = form(Pk, Ck, lk, m, pw + k * NS, c, a, ac, lc2);
        e_plate[k] = dg[k] * square_integral_one(ac, lc2, q, t);
        stuck[k] = st;
    }
}

/* The exact phase of each run from its mode's basis (hasta_ctrl/sim/robot.py RobotBases.phase;
 * the formulas of modal.FlightBasis.start and StanceBasis.start). Bases are indexed by the run's
 * index idx[k] in the batch; per tendon state t (0 retracted, 1 released):
 *   flight: T, Tinv (4x4), W (4 x mf), Vinv (mf x 2), q_eq (2), a_cm, lam (mf)
 *   stance: V (4 x ms), Vinv (ms x 4), z_eq (4), lam (ms)
 * plate: massive, kappa, V (2 x mp), Vinv (mp x 2), lam (mp). Output layout (M modes): free:
 * the leg's modes, then the plate's; contact: the stance's; the rest zero (lam -1). */
typedef struct {
    const double *T, *Tinv, *q_eq, *a_cm;
    const double complex *W, *Vinv, *lam;
} FlightArrays;
typedef struct {
    const double complex *V, *Vinv, *lam;
    const double *z_eq;
} StanceArrays;

void hasta_robot_phase(long n, const long *idx, const double *z0, const unsigned char *contact,
                       const signed char *tendon, const FlightArrays *fb, long mf,
                       const StanceArrays *sb, long ms, const unsigned char *massive,
                       const double *kappa, const double complex *pV,
                       const double complex *pVinv, const double complex *plam, long mp, long M,
                       double *P, double complex *C, double complex *lam) {
    for (long k = 0; k < n; ++k) {
        long g = idx[k];
        const double *z = z0 + k * NS;
        double *Pk = P + k * NS * 3;
        double complex *Ck = C + k * NS * M, *lk = lam + k * M;
        for (long q = 0; q < NS * 3; ++q) Pk[q] = 0.0;
        for (long q = 0; q < NS * M; ++q) Ck[q] = 0.0;
        for (long i = 0; i < M; ++i) lk[i] = -1.0;
        int t = tendon[k];
        if (contact[k]) {
            const StanceArrays *b = sb + t;
            const double complex *V = b->V + g * 4 * ms, *Vi = b->Vinv + g * ms * 4;
            const double *ze = b->z_eq + g * 4;
            double d[4];
            for (long j = 0; j < 4; ++j) d[j] = z[j] - ze[j];
            for (long i = 0; i < ms; ++i) {
                double complex gamma = Vi[i * 4] * d[0];
                for (long j = 1; j < 4; ++j) gamma = gamma + Vi[i * 4 + j] * d[j];
                for (long r = 0; r < 4; ++r) Ck[r * M + i] = V[r * ms + i] * gamma;
                lk[i] = b->lam[g * ms + i];
            }
            for (long r = 0; r < 4; ++r) Pk[3 * r] = ze[r];
            for (long q = 0; q < 3; ++q) {
                Pk[3 * 4 + q] = Pk[3 * 2 + q];
                Pk[3 * 5 + q] = Pk[3 * 3 + q];
            }
            for (long i = 0; i < M; ++i) {
                Ck[4 * M + i] = Ck[2 * M + i];
                Ck[5 * M + i] = Ck[3 * M + i];
            }
            continue;
        }
        const FlightArrays *b = fb + t;
        const double *T = b->T + g * 16, *Ti = b->Tinv + g * 16, *qe = b->q_eq + g * 2;
        const double complex *W = b->W + g * 4 * mf, *Vi = b->Vinv + g * mf * 2;
        double y[4], a_cm = b->a_cm[g];
        flight_coords(T, z, y);
        for (long i = 0; i < mf; ++i) {
            double complex gamma = Vi[i * 2] * (y[2] - qe[0]) + Vi[i * 2 + 1] * (y[3] - qe[1]);
            for (long r = 0; r < 4; ++r) Ck[r * M + i] = W[r * mf + i] * gamma;
            lk[i] = b->lam[g * mf + i];
        }
        flight_poly(Ti, y, qe, a_cm, Pk);
        for (long r = 0; r < 4; ++r) {
            double complex modal = 0.0;
            for (long i = 0; i < mf; ++i) modal = i ? modal + Ck[r * M + i] : Ck[r * M];
            Pk[3 * r] = z[r] - creal(modal); /* reproduces z0 exactly at s = 0 */
        }
        if (massive[g]) {
            const double complex *pv = pV + g * 2 * mp, *pvi = pVinv + g * mp * 2;
            for (long i = 0; i < mp; ++i) {
                double complex gamma = pvi[i * 2] * z[4] + pvi[i * 2 + 1] * z[5];
                Ck[4 * M + mf + i] = pv[i] * gamma;
                Ck[5 * M + mf + i] = pv[mp + i] * gamma;
                lk[mf + i] = plam[g * mp + i];
            }
        } else if (kappa[g] > 0.0) {
            Ck[4 * M + mf] = z[4];
            Ck[5 * M + mf] = z[5];
            lk[mf] = -kappa[g];
        } else {
            Pk[3 * 4] = z[4];
            Pk[3 * 5] = z[5];
        }
    }
}

/* ---- The paper's hop as one fused pass (hasta_ctrl/sim/return_map.py HopMap.hop, fused) ----
 * Per run, from the flight start state z0 (x_b, v_b, x_t, v_t):
 *   flight phase (modal.FlightBasis.start), touchdown T_f = first downward zero of
 *   w_td . z + w0_td in (0, flight_limit], z_td = z(T_f); stance phase (StanceBasis.start),
 *   lift-off T_s = first upward zero of w_lo . z + w0_lo in (0, stance_limit], z_lo = z(T_s);
 * the closed-form start checks and outcome codes of HopMap._hop, and optionally the Jacobian
 *   dT_f = -w_td^T Phi_f / (w_td . f_f),  dz_td = Phi_f + f_f dT_f^T,
 *   dT_s = -w_lo^T Phi_s dz_td / (w_lo . f_s),  dP/dz0 = Phi_s dz_td + f_s dT_s^T
 * with the flows e^{A s} = sum_k c_k(s) O_k of HopMap._operators. The same formulas as the
 * NumPy path, which stays the reference: equal to rounding (NumPy's complex products may fuse
 * multiply-adds), not bit for bit. Bases are the map's distinct ones (fu, su per run). */
typedef struct {
    const long *fu, *su;
    long mf, ms;
    const double *fT, *fTinv, *fq_eq, *fa_cm, *fops; /* flight: (nf,16) (nf,16) (nf,2) (nf) */
    const double complex *fW, *fVinv, *flam;        /* (nf,4,mf) (nf,mf,2) (nf,mf) */
    const double complex *sV, *sVinv, *slam;        /* stance: (ns,4,ms) (ns,ms,4) (ns,ms) */
    const double *sz_eq, *sops;                     /* (ns,4), (ns, 2 ms, 16) */
    const double *td_w, *td_w0, *lo_w, *lo_w0;      /* per run: (N,4) (N) (N,4) (N) */
    const double *A_f, *b_f, *A_s, *b_s;            /* per run: (N,16) (N,4) (N,16) (N,4) */
    const signed char *code0;                       /* per run: 0 or 3 (no modes) */
    double flight_limit, stance_limit, start_tol, time_tol;
    long max_iter;
} HopArrays;

static double complex cmul(double complex x, double complex y) {
    return (creal(x) * creal(y) - cimag(x) * cimag(y)) +
           I * (creal(x) * cimag(y) + cimag(x) * creal(y));
}

/* Does the phase (P, C) reproduce z0 at s = 0 (return_map._start_error)? 1 if not. */
static int start_error(const double *P, const double complex *C, const double complex *lk,
                       long m, const double *z0, double tol) {
    double zero = 0.0;
    for (long i = 0; i < m; ++i) zero += creal(lk[i]) * 0.0 + cimag(lk[i]) * 0.0;
    for (long r = 0; r < 4; ++r) {
        double st = P[3 * r] + 0.0 * (P[3 * r + 1] + 0.0 * P[3 * r + 2]);
        double modal = 0.0;
        for (long i = 0; i < m; ++i) modal += creal(C[r * m + i]) - cimag(C[r * m + i]) * 0.0;
        double err = fabs(st + modal + zero - z0[r]);
        if (!(err <= tol + 1e-12 * fabs(z0[r]))) return 1;
    }
    return 0;
}

/* z(s) of the phase (P, C, lam) */
static void phase_state(const double *P, const double complex *C, const double complex *lk,
                        long m, double s, double *z) {
    double complex e[MAXM];
    for (long i = 0; i < m; ++i) e[i] = cexp(lk[i] * s);
    for (long r = 0; r < 4; ++r) {
        double modal = 0.0;
        for (long i = 0; i < m; ++i) modal += creal(cmul(C[r * m + i], e[i]));
        z[r] = P[3 * r] + s * (P[3 * r + 1] + s * P[3 * r + 2]) + modal;
    }
}

/* The functional w . z + w0 of the phase: c (3), a (m) */
static void functional(const double *P, const double complex *C, long m, const double *w,
                       double w0, double *c, double complex *a) {
    for (long q = 0; q < 3; ++q) {
        double acc = P[q] * w[0];
        for (long j = 1; j < 4; ++j) acc = acc + P[3 * j + q] * w[j];
        c[q] = acc;
    }
    c[0] += w0;
    for (long i = 0; i < m; ++i) {
        double complex acc = C[i] * w[0];
        for (long j = 1; j < 4; ++j) acc = acc + C[j * m + i] * w[j];
        a[i] = acc;
    }
}

/* e^{A s} (row-major 4 x 4) = sum_k c_k O_k, O (terms, 16) */
static void flow(const double *O, const double *coef, long terms, double *out) {
    for (long j = 0; j < 16; ++j) out[j] = 0.0;
    for (long k = 0; k < terms; ++k)
        for (long j = 0; j < 16; ++j) out[j] += coef[k] * O[16 * k + j];
}

/* The first crossing of w . z + w0 by each run's phase (P, C, lam) in `direction` in (0, smax]
 * and whether the phase reproduces its start z0 (HopMap._hop's functional, first_crossing and
 * _start_error, for phases built by NumPy: the functional's sums are NumPy's, in its order, and
 * a real weight times a complex coefficient is exact either way, so the numbers are those of
 * the NumPy calls, with the compiled search that both use). */
void hasta_phase_crossing(long n, long m, const double *P, const double complex *C,
                          const double complex *lam, const double *z0, const double *w,
                          const double *w0, double smax, int direction, double start_tol,
                          double time_tol, long max_iter, double *root, unsigned char *found,
                          unsigned char *stuck, unsigned char *bad) {
    double c[3];
    double complex a[MAXM];
    for (long k = 0; k < n; ++k) {
        const double *Pk = P + 12 * k;
        const double complex *Ck = C + 4 * m * k, *lk = lam + m * k;
        functional(Pk, Ck, m, w + 4 * k, w0[k], c, a);
        double r = NAN;
        int st = march(c, a, lk, m, 0.0, smax, direction, time_tol, max_iter, &r, 1);
        root[k] = st == 1 ? r : NAN;
        found[k] = st == 1;
        stuck[k] = st == -1;
        bad[k] = (unsigned char)start_error(Pk, Ck, lk, m, z0 + 4 * k, start_tol);
    }
}

/* A state Jacobian phi (4x4, row-major) carried through a guard event: the event time's
 * gradient g = -(w^T phi) / rate with rate = w . f (f the field before the event), and the
 * saltation out = phi + f g^T. */
static void saltation(const double *w, const double *phi, const double *f, double rate,
                      double *g, double *out) {
    for (long j = 0; j < 4; ++j) {
        double acc = 0.0;
        for (long r = 0; r < 4; ++r) acc += w[r] * phi[4 * r + j];
        g[j] = -acc / rate;
    }
    for (long r = 0; r < 4; ++r)
        for (long j = 0; j < 4; ++j) out[4 * r + j] = phi[4 * r + j] + f[r] * g[j];
}

/* dP/dz0 (row-major 4 x 4) and the event times' gradients of run g's hop with touchdown
 * state ztd at tf and lift-off state zlo at ts */
static void hop_jacobian(const HopArrays *h, long g, const double *ztd, const double *zlo,
                         double tf, double ts, double *jac, double *dT_f, double *dT_s) {
    const long mf = h->mf, ms = h->ms, f = h->fu[g], sb = h->su[g];
    const double complex *lf = h->flam + mf * f, *ls = h->slam + ms * sb;
    /* the Jacobian: flows at the event times, vector fields, event-time gradients */
    double coef[2 + 2 * MAXM], phf[16], phs[16], ff[4], fs[4];
    coef[0] = 1.0;
    coef[1] = tf;
    for (long i = 0; i < mf; ++i) {
        double complex e = cexp(lf[i] * tf);
        coef[2 + i] = creal(e);
        coef[2 + mf + i] = -cimag(e);
    }
    flow(h->fops + 16 * (2 + 2 * mf) * f, coef, 2 + 2 * mf, phf);
    for (long i = 0; i < ms; ++i) {
        double complex e = cexp(ls[i] * ts);
        coef[i] = creal(e);
        coef[ms + i] = -cimag(e);
    }
    flow(h->sops + 16 * 2 * ms * sb, coef, 2 * ms, phs);
    const double *Af = h->A_f + 16 * g, *bf = h->b_f + 4 * g;
    const double *As = h->A_s + 16 * g, *bs = h->b_s + 4 * g;
    for (long r = 0; r < 4; ++r) {
        ff[r] = bf[r];
        fs[r] = bs[r];
        for (long j = 0; j < 4; ++j) {
            ff[r] += Af[4 * r + j] * ztd[j];
            fs[r] += As[4 * r + j] * zlo[j];
        }
    }
    const double *wt = h->td_w + 4 * g, *wl = h->lo_w + 4 * g;
    double rate_td = 0.0, rate_lo = 0.0;
    for (long r = 0; r < 4; ++r) {
        rate_td += wt[r] * ff[r];
        rate_lo += wl[r] * fs[r];
    }
    double gf[4], dztd[16], dzlo[16], gs[4];
    saltation(wt, phf, ff, rate_td, gf, dztd); /* through the touchdown */
    for (long r = 0; r < 4; ++r)
        for (long j = 0; j < 4; ++j) {
            double acc = 0.0;
            for (long q = 0; q < 4; ++q) acc += phs[4 * r + q] * dztd[4 * q + j];
            dzlo[4 * r + j] = acc;
        }
    saltation(wl, dzlo, fs, rate_lo, gs, jac); /* through the lift-off */
    for (long j = 0; j < 4; ++j) {
        dT_f[j] = gf[j];
        dT_s[j] = gs[j];
    }
}

/* reason codes: 0 none, 1 flight lost precision, 2 touchdown stuck, 3 lift-off stuck,
 * 4 stance lost precision, 5 not finite at lift-off; codes as return_map.HOP_STATUSES */
void hasta_hop(const HopArrays *h, long n, const long *idx, const double *z0, int jacobian,
               double *z_td, double *z_lo, double *T_f, double *T_s, signed char *code,
               signed char *why, double *fP, double complex *fC, double *sP,
               double complex *sC, double *jac, double *dT_f, double *dT_s) {
    const long mf = h->mf, ms = h->ms;
    double c[3];
    double complex a[MAXM];
    for (long k = 0; k < n; ++k) {
        const long g = idx[k], f = h->fu[g], sb = h->su[g];
        const double *z = z0 + 4 * k;
        signed char cd = h->code0[g], rs = 0;
#define FAIL(cond, r) \
    if ((cond) && cd == 0) { cd = 3; rs = (r); }
        /* flight phase */
        const double *T = h->fT + 16 * f, *Ti = h->fTinv + 16 * f, *qe = h->fq_eq + 2 * f;
        const double complex *W = h->fW + 4 * mf * f, *Vi = h->fVinv + 2 * mf * f;
        const double complex *lf = h->flam + mf * f;
        double *P = fP + 12 * k;
        double complex *C = fC + 4 * mf * k;
        double y[4], a_cm = h->fa_cm[f];
        flight_coords(T, z, y);
        for (long i = 0; i < mf; ++i) {
            double complex gamma = Vi[2 * i] * (y[2] - qe[0]) + Vi[2 * i + 1] * (y[3] - qe[1]);
            for (long r = 0; r < 4; ++r) C[r * mf + i] = cmul(W[r * mf + i], gamma);
        }
        flight_poly(Ti, y, qe, a_cm, P);
        for (long r = 0; r < 4; ++r) {
            double modal = 0.0;
            for (long i = 0; i < mf; ++i) modal += creal(C[r * mf + i]);
            P[3 * r] = z[r] - modal; /* reproduces z0 exactly at s = 0 */
        }
        functional(P, C, mf, h->td_w + 4 * g, h->td_w0[g], c, a);
        double tf = NAN;
        int st = march(c, a, lf, mf, 0.0, h->flight_limit, -1, h->time_tol, h->max_iter, &tf, 1);
        int found = st == 1;
        FAIL(start_error(P, C, lf, mf, z, h->start_tol), 1);
        FAIL(st == -1, 2);
        if (!found && cd == 0) cd = 1;
        if (!found) tf = 0.0;
        double *ztd = z_td + 4 * k;
        phase_state(P, C, lf, mf, tf, ztd);
        /* stance phase */
        const double complex *V = h->sV + 4 * ms * sb, *Si = h->sVinv + 4 * ms * sb;
        const double complex *ls = h->slam + ms * sb;
        const double *ze = h->sz_eq + 4 * sb;
        double *Q = sP + 12 * k;
        double complex *D = sC + 4 * ms * k;
        double d[4];
        for (long j = 0; j < 4; ++j) d[j] = ztd[j] - ze[j];
        for (long i = 0; i < ms; ++i) {
            double complex gamma = Si[4 * i] * d[0];
            for (long j = 1; j < 4; ++j) gamma = gamma + Si[4 * i + j] * d[j];
            for (long r = 0; r < 4; ++r) D[r * ms + i] = cmul(V[r * ms + i], gamma);
        }
        for (long r = 0; r < 4; ++r) {
            Q[3 * r] = ze[r];
            Q[3 * r + 1] = Q[3 * r + 2] = 0.0;
        }
        functional(Q, D, ms, h->lo_w + 4 * g, h->lo_w0[g], c, a);
        double ts = NAN;
        st = march(c, a, ls, ms, 0.0, h->stance_limit, +1, h->time_tol, h->max_iter, &ts, 1);
        int lifted = st == 1;
        FAIL(st == -1 && found, 3);
        FAIL(found && start_error(Q, D, ls, ms, ztd, h->start_tol), 4);
        if (found && !lifted && cd == 0) cd = 2;
        if (!lifted) ts = 0.0;
        double *zlo = z_lo + 4 * k;
        phase_state(Q, D, ls, ms, ts, zlo);
        FAIL(!(isfinite(zlo[0]) && isfinite(zlo[1]) && isfinite(zlo[2]) && isfinite(zlo[3])), 5);
#undef FAIL
        T_f[k] = tf;
        T_s[k] = ts;
        code[k] = cd;
        why[k] = rs;
        if (jacobian)
            hop_jacobian(h, g, ztd, zlo, tf, ts, jac + 16 * k, dT_f + 4 * k, dT_s + 4 * k);
    }
}

/* The Jacobian alone, of hops already evaluated (the simulator's, from HopMap._hop). */
void hasta_hop_jacobian(const HopArrays *h, long n, const long *idx, const double *z_td,
                        const double *z_lo, const double *T_f, const double *T_s, double *jac,
                        double *dT_f, double *dT_s) {
    for (long k = 0; k < n; ++k)
        hop_jacobian(h, idx[k], z_td + 4 * k, z_lo + 4 * k, T_f[k], T_s[k], jac + 16 * k,
                     dT_f + 4 * k, dT_s + 4 * k);
}

/* ---- The ground estimator's episode map (hasta_ctrl/process_model.py evaluate) ----
 * Per row, from the state z0 (x_b, v_b, x_t, v_t) and the plate height r0 at t_a, the chain of
 * the program's steps in order: each phase in the P/C form above (free: the leg's flight basis
 * for its tendon state, flight_coords/flight_poly; contact: z_eq + Re V diag(e^{lam s}) V^-1
 * (z0 - z_eq) on the row's ground), the compressions c = l - x_b + x_t at the samples ts in
 * [cur, T) of each phase, each guard event by Newton from the given start (clipped to 5 ms a
 * step, converged when a step is at most newton_tol), with the closest approach (Newton on the
 * guard's rate) for a row whose guard does not cross (not when ranking), each known-time event
 * at its time, and the plate r(s) = r0 e^{-kappa s} while free (robot physics), r = x_t in
 * contact. The same formulas, checks and order as process_model._evaluate, per row instead
 * of per batch (the NumPy path stays the reference: equal to rounding). Guards: start
 * x_t - r (robot) or x_t, end F_g = -k_g x_t - d_g v_t, lift x_b - x_t - l, timer the
 * touchdown plus delay. */
enum { EP_START, EP_END, EP_LIFT, EP_TIMER, EP_RELEASE, EP_RETRACT, EP_LEG };
typedef struct {
    long n_steps, n_ts, n_edges, mf, n_grounds, robot, leg0, rank_only, iterations;
    const long *kind, *edge, *leg, *slot; /* per step (kind, edge, new leg); per leg: contact slot */
    const double *t_known, *mid, *ts;     /* per step; the samples */
    double t_a, t_close, l, delay, max_offset, newton_tol;
    /* flight, per leg and tendon state: T, Tinv (16), q_eq (2), a_cm; W (4 x mf), Vinv (mf x 2),
     * lam (mf); the tendon changes q_eq only */
    const double *fT, *fTinv, *fq_eq, *fa;
    const double complex *fW, *fVinv, *flam;
    /* contact, per slot and ground: lam (4), V (4 x 4) and room for Vinv (4 x 4) in one row
     * of 36, and room for z_eq (2 tendon states x 4); per slot: the offsets b (2 x 4, NaN
     * for a tendon state the physics has not) */
    double complex *cbasis;
    double *czeq;
    const double *cb;
} EpisodeArrays;

/* The inverse of a complex 4 x 4 matrix (Gauss-Jordan, partial pivoting); NaN if singular. */
static void ep_inverse4(const double complex *M, double complex *out) {
    double complex a[4][8];
    for (long r = 0; r < 4; ++r)
        for (long q = 0; q < 8; ++q) a[r][q] = q < 4 ? M[4 * r + q] : (q - 4 == r ? 1.0 : 0.0);
    for (long col = 0; col < 4; ++col) {
        long piv = col;
        for (long r = col + 1; r < 4; ++r)
            if (cabs(a[r][col]) > cabs(a[piv][col])) piv = r;
        if (!(cabs(a[piv][col]) > 0.0)) {
            for (long q = 0; q < 16; ++q) out[q] = NAN;
            return;
        }
        if (piv != col)
            for (long q = 0; q < 8; ++q) {
                double complex t = a[col][q];
                a[col][q] = a[piv][q];
                a[piv][q] = t;
            }
        double complex inv = 1.0 / a[col][col];
        for (long q = 0; q < 8; ++q) a[col][q] = a[col][q] * inv;
        for (long r = 0; r < 4; ++r) {
            if (r == col) continue;
            double complex f = a[r][col];
            if (f == 0.0) continue;
            for (long q = 0; q < 8; ++q) a[r][q] = a[r][q] - f * a[col][q];
        }
    }
    for (long r = 0; r < 4; ++r)
        for (long q = 0; q < 4; ++q) out[4 * r + q] = a[r][q + 4];
}

/* Each contact basis's V^-1 and equilibria z_eq = -A^-1 b = -Re V diag(1/lam) V^-1 b. */
static void ep_contact_bases(const EpisodeArrays *p, long n_slots) {
    for (long base = 0; base < n_slots * p->n_grounds; ++base) {
        double complex *lk = p->cbasis + 36 * base, *V = lk + 4, *Vi = lk + 20;
        const double *b = p->cb + 8 * (base / p->n_grounds);
        ep_inverse4(V, Vi);
        for (long t = 0; t < 2; ++t) {
            double complex y[4];
            for (long i = 0; i < 4; ++i) {
                double complex acc = 0.0;
                for (long j = 0; j < 4; ++j) acc = acc + Vi[4 * i + j] * b[4 * t + j];
                y[i] = acc / lk[i];
            }
            for (long r = 0; r < 4; ++r) {
                double complex acc = 0.0;
                for (long i = 0; i < 4; ++i) acc = acc + V[4 * r + i] * y[i];
                p->czeq[8 * base + 4 * t + r] = -creal(acc);
            }
        }
    }
}

#define EPM 4 /* the modes' stride of an episode phase (a contact phase has 4) */

static double ep_clip(double x) { return x < -5e-3 ? -5e-3 : (x > 5e-3 ? 5e-3 : x); }
static double ep_safe(double x) {
    return x < 0.0 ? (x < -1e-9 ? x : -1e-9) : (x > 1e-9 ? x : 1e-9);
}

/* The phase of a row: P (4 x 3), C (4 x EPM), lam (m); whether its basis is sound. */
static int ep_phase(const EpisodeArrays *p, int contact, int tendon, long leg, long g,
                    const double *z, double *P, double complex *C, double complex *lam,
                    long *m) {
    for (long q = 0; q < 12; ++q) P[q] = 0.0;
    for (long q = 0; q < 4 * EPM; ++q) C[q] = 0.0;
    if (contact) {
        long s = p->slot[leg], base = s * p->n_grounds + g;
        const double complex *lk = p->cbasis + 36 * base, *V = lk + 4, *Vi = lk + 20;
        const double *ze = p->czeq + 8 * base + 4 * tendon;
        int ok = 1;
        double d[4];
        for (long j = 0; j < 4; ++j) {
            d[j] = z[j] - ze[j];
            ok &= isfinite(ze[j]) != 0;
        }
        for (long i = 0; i < 4; ++i) {
            double complex gamma = Vi[4 * i] * d[0];
            for (long j = 1; j < 4; ++j) gamma = gamma + Vi[4 * i + j] * d[j];
            for (long r = 0; r < 4; ++r) {
                C[r * EPM + i] = V[4 * r + i] * gamma;
                ok &= isfinite(creal(C[r * EPM + i])) && isfinite(cimag(C[r * EPM + i]));
            }
            lam[i] = lk[i];
            ok &= creal(lk[i]) < 0.0;
        }
        for (long r = 0; r < 4; ++r) P[3 * r] = ze[r];
        *m = 4;
        return ok;
    }
    long mf = p->mf, b = 2 * leg + tendon;
    const double *T = p->fT + 16 * leg, *Ti = p->fTinv + 16 * leg, *qe = p->fq_eq + 2 * b;
    const double complex *W = p->fW + 4 * mf * leg, *Vi = p->fVinv + 2 * mf * leg;
    double y[4];
    flight_coords(T, z, y);
    for (long i = 0; i < mf; ++i) {
        double complex gamma = Vi[i * 2] * (y[2] - qe[0]) + Vi[i * 2 + 1] * (y[3] - qe[1]);
        for (long r = 0; r < 4; ++r) C[r * EPM + i] = W[r * mf + i] * gamma;
        lam[i] = p->flam[mf * leg + i];
    }
    flight_poly(Ti, y, qe, p->fa[leg], P);
    for (long r = 0; r < 4; ++r) {
        double complex modal = 0.0;
        for (long i = 0; i < mf; ++i) modal = i ? modal + C[r * EPM + i] : C[r * EPM];
        P[3 * r] = z[r] - creal(modal); /* reproduces z0 exactly at s = 0 */
    }
    *m = mf;
    return 1;
}

/* z(s) and dz/ds of a phase */
static void ep_state_rate(const double *P, const double complex *C, const double complex *lam,
                          long m, double s, double *z, double *dz) {
    double complex e[EPM];
    for (long i = 0; i < m; ++i) e[i] = cexp(lam[i] * s);
    for (long r = 0; r < 4; ++r) {
        double v = 0.0, dv = 0.0;
        for (long i = 0; i < m; ++i) {
            double complex ce = cmul(C[r * EPM + i], e[i]);
            v += creal(ce);
            dv += creal(cmul(ce, lam[i]));
        }
        z[r] = P[3 * r] + s * (P[3 * r + 1] + s * P[3 * r + 2]) + v;
        if (dz) dz[r] = P[3 * r + 1] + 2.0 * s * P[3 * r + 2] + dv;
    }
}

/* The guard of kind and its rate at offset s (r0: the plate at the phase's start). */
static void ep_guard(const EpisodeArrays *p, long kind, const double *P, const double complex *C,
                     const double complex *lam, long m, double s, double r0, double k_g,
                     double d_g, double kappa, double *g, double *gp) {
    double z[4], dz[4];
    ep_state_rate(P, C, lam, m, s, z, dz);
    if (kind == EP_START) {
        *g = z[2];
        *gp = dz[2];
        if (p->robot) {
            double rr = r0 * exp(-kappa * s);
            *g -= rr;
            *gp += kappa * rr;
        }
    } else if (kind == EP_END) {
        *g = -k_g * z[2] - d_g * z[3];
        *gp = -k_g * dz[2] - d_g * dz[3];
    } else {
        *g = z[0] - z[2] - p->l;
        *gp = dz[0] - dz[2];
    }
}

/* Newton on a guard from s0 (see the section's comment); returns whether it is solved. */
static int ep_newton(const EpisodeArrays *p, long kind, const double *P, const double complex *C,
                     const double complex *lam, long m, double s0, double r0, double k_g,
                     double d_g, double kappa, double *s_out) {
    double s = s0, g, gp, step = NAN;
    long iters = p->rank_only ? 5 : p->iterations;
    for (long it = 0; it < iters; ++it) {
        ep_guard(p, kind, P, C, lam, m, s, r0, k_g, d_g, kappa, &g, &gp);
        step = ep_clip(g / ep_safe(gp));
        s = s - step;
        if (fabs(step) <= p->newton_tol) {
            *s_out = s;
            return 1;
        }
    }
    *s_out = s;
    if (p->rank_only) return 0;
    double s2 = s0;
    int near = 0;
    for (long it = 0; it < p->iterations; ++it) {
        double g1, gp1, g2, gp2;
        ep_guard(p, kind, P, C, lam, m, s2, r0, k_g, d_g, kappa, &g1, &gp1);
        ep_guard(p, kind, P, C, lam, m, s2 + 1e-6, r0, k_g, d_g, kappa, &g2, &gp2);
        double st = ep_clip(gp1 / ep_safe((gp2 - gp1) / 1e-6));
        s2 = s2 - st;
        near = fabs(st) <= 1e-9;
        if (near) break;
    }
    if (near) *s_out = s2;
    return near;
}

/* The compressions at the samples in [cur, T) of a phase, into c (the row's). */
static void ep_samples(const EpisodeArrays *p, const double *P, const double complex *C,
                       const double complex *lam, long m, double cur, double T, double *c) {
    const double *ts = p->ts;
    long lo = 0, hi = p->n_ts;
    while (lo < hi) { /* the first sample at or after cur */
        long mid = (lo + hi) / 2;
        if (ts[mid] < cur)
            lo = mid + 1;
        else
            hi = mid;
    }
    double wc0 = P[6] - P[0], wc1 = P[7] - P[1], wc2 = P[8] - P[2];
    double complex a[EPM];
    for (long i = 0; i < m; ++i) a[i] = C[2 * EPM + i] - C[i];
    /* e^{lam s} at the samples: exact at the first and every 16th, else advanced by the
     * factor e^{lam h} of the samples' spacing h while it repeats to 1e-15 s (a uniform log:
     * decimal sample times differ from a uniform grid by rounding, ~1e-17 s; |lam| 1e-15 and
     * at most 15 steps keep the error near 1e-12 of the mode's amplitude) */
    double complex e[EPM], f[EPM];
    double h_f = NAN, s_prev = NAN;
    for (long j = lo, k = 0; j < p->n_ts && ts[j] < T; ++j, ++k) {
        double s = ts[j] - cur, h = s - s_prev, v = 0.0;
        if (k % 16 == 0 || !(fabs(h - h_f) <= 1e-15)) {
            for (long i = 0; i < m; ++i) e[i] = cexp(lam[i] * s);
            if (k % 16 != 0) {
                for (long i = 0; i < m; ++i) f[i] = cexp(lam[i] * h);
                h_f = h;
            }
        } else {
            for (long i = 0; i < m; ++i) e[i] = cmul(e[i], f[i]);
        }
        for (long i = 0; i < m; ++i) v += creal(cmul(a[i], e[i]));
        c[j] = p->l + wc0 + s * (wc1 + s * wc2) + v;
        s_prev = s;
    }
}

/* inp (8 + n_steps rows of n): x_b, v_b, x_t, v_t, r0, k_g, d_g, kappa, then each step's
 * Newton start (NaN for a known time); out (NaN-filled): c (n x n_ts), ev (n x n_edges),
 * z_close (n x 5), t_td (n), t_end (n), T per step (n x n_steps); flags: ok (n, in: the row's
 * inputs finite), then per row and step whether Newton solved it and the row was ok after it
 * (n x n_steps each). */
void hasta_episode(const EpisodeArrays *p, long n, const double *inp, const long *ground,
                   unsigned char *flags, double *out, long n_slots) {
    double P[12], z[4];
    double complex C[4 * EPM], lam[EPM];
    const double *r0 = inp + 4 * n, *k_g = inp + 5 * n, *d_g = inp + 6 * n, *kappa = inp + 7 * n;
    const double *start = inp + 8 * n;
    double *c = out, *ev = c + n * p->n_ts, *z_close = ev + n * p->n_edges;
    double *t_td = z_close + 5 * n, *t_end = t_td + n, *T_steps = t_end + n;
    unsigned char *ok = flags, *good_steps = flags + n, *ok_steps = good_steps + n * p->n_steps;
    ep_contact_bases(p, n_slots);
    for (long k = 0; k < n; ++k) {
        long g = ground[k], leg = p->leg0, m = 0;
        int contact = 0, tendon = 0, td_set = 0, row_ok = ok[k];
        double cur = p->t_a, r = r0[k], kg = k_g[k], dg = d_g[k], kap = kappa[k];
        double *ck = c + k * p->n_ts;
        for (long j = 0; j < 4; ++j) z[j] = inp[j * n + k];
        t_td[k] = t_end[k] = NAN;
        for (long i = 0; i <= p->n_steps; ++i) {
            int last = i == p->n_steps;
            int sound = ep_phase(p, contact, tendon, leg, g, z, P, C, lam, &m);
            long kind = last ? -1 : p->kind[i];
            double T;
            if (contact && !last) row_ok &= sound;
            if (last) {
                T = p->t_close;
            } else if (kind == EP_TIMER) {
                T = t_td[k] + p->delay;
            } else if (kind <= EP_LIFT) {
                double s0 = start[i * n + k] - cur, s;
                if (s0 < 0.0) s0 = 0.0; /* as np.maximum(., 0): NaN stays NaN */
                int good = ep_newton(p, kind, P, C, lam, m, s0, r, kg, dg, kap, &s);
                T = cur + s;
                row_ok &= good && fabs(T - p->mid[i]) < p->max_offset;
                good_steps[k * p->n_steps + i] = (unsigned char)good;
            } else {
                T = p->t_known[i];
            }
            ep_samples(p, P, C, lam, m, cur, T, ck);
            double s = T - cur;
            ep_state_rate(P, C, lam, m, s, z, NULL);
            if (contact)
                r = z[2];
            else if (p->robot)
                r = r * exp(-kap * s);
            cur = T;
            if (last) break;
            T_steps[k * p->n_steps + i] = T;
            ok_steps[k * p->n_steps + i] = (unsigned char)row_ok;
            if (p->edge[i] >= 0) ev[k * p->n_edges + p->edge[i]] = T;
            if (kind == EP_START) {
                contact = 1;
                if (!td_set) {
                    t_td[k] = T;
                    td_set = 1;
                }
                if (!p->robot) tendon = 1;
            } else if (kind == EP_END || kind == EP_LIFT || kind == EP_TIMER) {
                contact = 0;
                t_end[k] = T;
                if (!p->robot) tendon = 0;
            } else if (kind == EP_RELEASE) {
                tendon = 1;
            } else if (kind == EP_RETRACT) {
                tendon = 0;
            } else if (kind == EP_LEG) {
                leg = p->leg[i];
            }
        }
        for (long j = 0; j < 4; ++j) z_close[5 * k + j] = z[j];
        z_close[5 * k + 4] = r;
        int fin = 1;
        for (long j = 0; j < p->n_ts; ++j) fin &= isfinite(ck[j]) != 0;
        for (long j = 0; j < 5; ++j) fin &= isfinite(z_close[5 * k + j]) != 0;
        for (long j = 0; j < p->n_edges; ++j) fin &= isfinite(ev[k * p->n_edges + j]) != 0;
        ok[k] = (unsigned char)(row_ok && fin);
    }
}

static struct PyModuleDef march_module = {PyModuleDef_HEAD_INIT, "_march",
                                          "Compiled event search (loaded with ctypes).", -1, NULL};

PyMODINIT_FUNC PyInit__march(void) { return PyModule_Create(&march_module); }
