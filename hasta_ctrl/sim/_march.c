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
                 double *root) {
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
            double complex ae = ak[i] * E * (cos(omega * s) + I * sin(omega * s));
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
                       time_tol, max_iter, &r);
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

/* Maximum of a position functional over [0, T] per run: its endpoints and its value at every
 * downward zero of the velocity functional (same modes), as events.maximum_on_interval. */
void hasta_maximum(long n, long m, const double *pc, const double complex *pa, const double *vc,
                   const double complex *va, const double complex *lam, const double *T,
                   double time_tol, long max_iter, double *best, unsigned char *stuck) {
    for (long k = 0; k < n; ++k) {
        const double *pck = pc + 3 * k, *vck = vc + 3 * k;
        const double complex *pak = pa + k * m, *vak = va + k * m, *lk = lam + k * m;
        double b = value(pck, pak, lk, m, 0.0), end = value(pck, pak, lk, m, T[k]);
        double s = 0.0, r = NAN;
        if (end > b) b = end;
        stuck[k] = 0;
        for (;;) {
            int st = march(vck, vak, lk, m, s, T[k], -1, time_tol, max_iter, &r);
            if (st != 1) {
                stuck[k] = st == -1;
                break;
            }
            double v = value(pck, pak, lk, m, r);
            if (v > b) b = v;
            s = r + NUDGE_S;
        }
        best[k] = b;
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

void hasta_square_integral(long n, long m, const double complex *a, const double complex *lam,
                           const double *T, double *out) {
    double complex e[MAXM];
    for (long k = 0; k < n; ++k) {
        const double complex *ak = a + k * m, *lk = lam + k * m;
        double t = T[k], total = 0.0;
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
        out[k] = 0.5 * total;
    }
}

static struct PyModuleDef march_module = {PyModuleDef_HEAD_INIT, "_march",
                                          "Compiled event search (loaded with ctypes).", -1, NULL};

PyMODINIT_FUNC PyInit__march(void) { return PyModule_Create(&march_module); }
