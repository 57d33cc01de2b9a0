/*
 * agents/_cstep.c -- one robot's control period, compiled (CPython extension nhfleet.agents._cstep).
 *
 * What one call of step() does, for one robot i and one period [t0, t1] (Python reference
 * implementation: nhfleet.agents.sampled.SampledAgent.step on the scipy path):
 *
 *   - the neighbour sum S_i(t) = sum_j a_ij z_j(t - tau_ij) as the hold reconstructs it from
 *     a snapshot of the newest delivered samples (nhfleet.agents.sampled.held_value): "foh"
 *     S(t) = sum_j w_j (z_j + zdot_j min(t - td_j, horizon)); "zoh" S = sum_j w_j z_j and the
 *     whole input u held at its value at t0;
 *   - the distributed law (17)/(22)/(27)/(31) (nhfleet.agents.law.control_input) on the robot's own
 *     chained-form state z = Phi(q, t) of Eq. (3), or the barred Eq. (34) with a formation
 *     offset (nhfleet.agents.chained.q_to_z);
 *   - u -> nu, the inverse of the feedback of Eq. (3) with the ERRATA-corrected u3
 *     (nhfleet.agents.chained.u_to_nu), and the plant (2) (nhfleet.agents.plant.plant_rhs);
 *   - the two charts of nhfleet.agents.plant_integrator: the beta chart (x, y, theta, b1, b2) and,
 *     inside the thin neighbourhood where both |sin(b2 - b1)| and |sin b1 sin b2| are below
 *     delta, the steering chart (x, y, theta, A, B), A = sin b1 sin b2 / sin(b2 - b1),
 *     B = sin(b1 + b2) / sin(b2 - b1), in which the blow-up point of the closed loop is
 *     smooth; entry when max(margins) < delta, exit when |sin(b2 - b1)| > 2 delta
 *     (hysteresis), the genuine singular set of Remark 1 (|A| > 1e6 on entry) an error;
 *   - Dormand & Prince's explicit Runge-Kutta 8(5,3) (DOP853) with its error estimator and
 *     step-size control, the same rtol/atol semantics as scipy's solve_ivp (componentwise
 *     scale atol + rtol max(|y_n|, |y_n+1|), RMS norm), the initial step of Hairer, Norsett &
 *     Wanner (1993, Sec. II.4), and event location for the chart switches: the sign of the
 *     event function is checked at every accepted step, a root is found with Brent's method
 *     on the 7th-order continuous extension, and a step of the beta chart whose stages probe
 *     the neighbourhood of the blow-up point while its end point is outside is halved
 *     (so the integrator never steps across that point in the beta chart);
 *   - the smallest singular margins over the accepted steps, the count of right-hand-side
 *     evaluations and an evaluation budget;
 *   - on failure (singular set, budget, step size collapsing, a non-finite value) the
 *     saturated fallback of SampledAgent._saturated_step: the plant in the beta chart with
 *     the wheel inputs clipped to nu_limit (non-finite ones zero), looser tolerances, at
 *     most (t1 - t0) / 8 per step; if that fails too, the state is held;
 *   - the state, z, q, the input u and zdot (Eq. 4) at t1, and the wheel input nu at t1.
 *
 * round() integrates a lockstep round (the periods a grant opens) in one call: before each
 * period it makes the in-neighbours' samples usable as NeighbourLink.advance does and
 * counts what SampledAgent.step counts, then integrates the period as step() does; it
 * stops after a period that is not ok, or before one with an in-neighbour of no sample
 * (SampledAgent.step_round leaves that period to step()).
 *
 * No numpy C API: arrays come in and go out through the buffer protocol (float64, C order).
 * The layout of the parameter and output vectors is defined once, in agents/cstep.py
 * (P_* and O_* there mirror the enums below).
 *
 * The DOP853 tableau below is the published one (Hairer, Norsett & Wanner, "Solving
 * Ordinary Differential Equations I", 2nd ed., 1993, Sec. II.10; the same numbers scipy's
 * DOP853 uses), rounded to double precision.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <float.h>
#include <math.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define NX 5
#define N_STAGES 12
#define A_MAX 1e6          /* beyond it, a tiny sin(b2 - b1) is the true singular set */
#ifndef PROBE_H_MIN
#define PROBE_H_MIN 1e-9   /* no step halving for the blow-up probe below this step, s */
#endif
#define MAX_SEGMENTS 10000 /* chart switches in one call: a runaway guard */

/* ------------------------------------------------------------------------------------------
 * Parameter vector (agents/cstep.py: P_*) and output vector (O_*).
 */
enum {
    P_LR, P_RHO, P_G1, P_G2, P_DEGREE, P_P, P_Q, P_K, P_PX, P_PY, P_HOLD, P_HORIZON,
    P_RTOL, P_ATOL, P_DELTA, P_MAX_NFEV, P_NU1, P_NU2, P_NU3, P_SAT_RTOL, P_SAT_ATOL,
    P_U1, P_U2, P_U3, P_MAX_STEP, P_COUNT
};
enum {
    O_X = 0, O_CHART = 5, O_K = 6, O_Z = 8, O_Q = 13, O_U = 18, O_ZDOT = 21, O_NU = 26,
    O_MARGINS = 29, O_MMIN = 31, O_NFEV = 33, O_STATUS = 34, O_T_FAIL = 35,
    O_NFEV_FAIL = 36, O_SAT_STATUS = 37, O_SAT_T_FAIL = 38, O_HELD = 39,
    O_NONFINITE_STATE = 40, O_NONFINITE_INPUT = 41, O_SWITCHES = 42, O_NFEV_MAIN = 43,
    O_NFEV_SAT = 44, O_COUNT = 45
};
enum { HOLD_ZOH = 0, HOLD_FOH = 1, HOLD_GIVEN = 2 };
enum {
    ST_OK = 0, ST_STEP_TOO_SMALL = 1, ST_SINGULAR = 2, ST_BUDGET = 3, ST_NONFINITE = 4
};

/* ------------------------------------------------------------------------------------------
 * DOP853 tableau: nodes C, stage matrix A (row 12 holds the weights b of the 8th-order
 * solution; rows 13-15 the extra stages of the continuous extension), the 5th- and
 * 3rd-order error weights E5, E3 and the dense-output matrix D.
 */
static const double RK_C[16] = {
    0.0,
    0.05260015195876773,
    0.0789002279381516,
    0.1183503419072274,
    0.2816496580927726,
    0.3333333333333333,
    0.25,
    0.3076923076923077,
    0.6512820512820513,
    0.6,
    0.8571428571428571,
    1.0,
    1.0,
    0.1,
    0.2,
    0.7777777777777778};
static const double RK_A[16][15] = {
    {0.0},
    {0.05260015195876773},
    {0.0197250569845379, 0.0591751709536137},
    {0.02958758547680685, 0.0, 0.08876275643042054},
    {0.2413651341592667, 0.0, -0.8845494793282861, 0.924834003261792},
    {0.037037037037037035, 0.0, 0.0, 0.17082860872947386, 0.12546768756682242},
    {0.037109375, 0.0, 0.0, 0.17025221101954405, 0.06021653898045596, -0.017578125},
    {0.03709200011850479, 0.0, 0.0, 0.17038392571223998, 0.10726203044637328, -0.015319437748624402, 0.008273789163814023},
    {0.6241109587160757, 0.0, 0.0, -3.3608926294469414, -0.868219346841726, 27.59209969944671, 20.154067550477894, -43.48988418106996},
    {0.47766253643826434, 0.0, 0.0, -2.4881146199716677, -0.590290826836843, 21.230051448181193, 15.279233632882423, -33.28821096898486, -0.020331201708508627},
    {-0.9371424300859873, 0.0, 0.0, 5.186372428844064, 1.0914373489967295, -8.149787010746927, -18.52006565999696, 22.739487099350505, 2.4936055526796523, -3.0467644718982196},
    {2.273310147516538, 0.0, 0.0, -10.53449546673725, -2.0008720582248625, -17.9589318631188, 27.94888452941996, -2.8589982771350235, -8.87285693353063, 12.360567175794303, 0.6433927460157636},
    {0.054293734116568765, 0.0, 0.0, 0.0, 0.0, 4.450312892752409, 1.8915178993145003, -5.801203960010585, 0.3111643669578199, -0.1521609496625161, 0.20136540080403034, 0.04471061572777259},
    {0.056167502283047954, 0.0, 0.0, 0.0, 0.0, 0.0, 0.25350021021662483, -0.2462390374708025, -0.12419142326381637, 0.15329179827876568, 0.00820105229563469, 0.007567897660545699, -0.008298},
    {0.03183464816350214, 0.0, 0.0, 0.0, 0.0, 0.028300909672366776, 0.053541988307438566, -0.05492374857139099, 0.0, 0.0, -0.00010834732869724932, 0.0003825710908356584, -0.00034046500868740456, 0.1413124436746325},
    {-0.42889630158379194, 0.0, 0.0, 0.0, 0.0, -4.697621415361164, 7.683421196062599, 4.06898981839711, 0.3567271874552811, 0.0, 0.0, 0.0, -0.0013990241651590145, 2.9475147891527724, -9.15095847217987}};
static const double RK_E3[12] = {
    -0.18980075407240762,
    0.0,
    0.0,
    0.0,
    0.0,
    4.450312892752409,
    1.8915178993145003,
    -5.801203960010585,
    -0.4226823213237919,
    -0.1521609496625161,
    0.20136540080403034,
    0.02265179219836082};
static const double RK_E5[12] = {
    0.01312004499419488,
    0.0,
    0.0,
    0.0,
    0.0,
    -1.2251564463762044,
    -0.4957589496572502,
    1.6643771824549864,
    -0.35032884874997366,
    0.3341791187130175,
    0.08192320648511571,
    -0.022355307863886294};
static const double RK_D[4][16] = {
    {-8.428938276109013, 0.0, 0.0, 0.0, 0.0, 0.5667149535193777, -3.0689499459498917, 2.38466765651207, 2.117034582445028, -0.871391583777973, 2.2404374302607883, 0.6315787787694688, -0.08899033645133331, 18.148505520854727, -9.194632392478356, -4.436036387594894},
    {10.427508642579134, 0.0, 0.0, 0.0, 0.0, 242.28349177525817, 165.20045171727028, -374.5467547226902, -22.113666853125306, 7.733432668472264, -30.674084731089398, -9.332130526430229, 15.697238121770845, -31.139403219565178, -9.35292435884448, 35.81684148639408},
    {19.985053242002433, 0.0, 0.0, 0.0, 0.0, -387.0373087493518, -189.17813819516758, 527.8081592054236, -11.57390253995963, 6.8812326946963, -1.0006050966910838, 0.7777137798053443, -2.778205752353508, -60.19669523126412, 84.32040550667716, 11.99229113618279},
    {-25.69393346270375, 0.0, 0.0, 0.0, 0.0, -154.18974869023643, -231.5293791760455, 357.6391179106141, 93.40532418362432, -37.45832313645163, 104.0996495089623, 29.8402934266605, -43.53345659001114, 96.32455395918828, -39.17726167561544, -149.72683625798564}};

/* ------------------------------------------------------------------------------------------
 * The problem: one robot, its law and its neighbours' snapshot.
 */
typedef struct {
    double w, z[NX], zd[NX], td;
} Neighbour;

typedef struct {
    double l_r, rho, g1, g2;   /* Transform of Eq. (3) */
    double d, p, q, k;         /* in-degree and pinning gains of the law */
    double px, py;             /* formation offset of Eq. (34), zero for Eq. (3) */
    int hold;
    double horizon;
    Py_ssize_t m;
    const Neighbour *nb;
    double u_held[3];
    int saturate;              /* saturated fallback: clip nu, beta chart only */
    double nu_lim[3];
    long nfev, budget;         /* budget < 0: unbounded */
    double clk_t, sin_t, cos_t; /* sin t and cos t of the last t asked (clock_at) */
    double t_over;             /* where the budget ran out */
    double probe;              /* smallest max(|s21|, |s1 s2|) of the beta-chart calls */
} Ctx;

typedef struct {
    double rtol, atol, delta, max_step;
    int events;                /* chart switching on (off in the saturated fallback) */
} Opts;

typedef struct {
    int status;
    double t_fail;
    double mmin[2];
    long switches;
} Res;

static int finite_n(const double *v, int n)
{
    for (int i = 0; i < n; ++i)
        if (!isfinite(v[i]))
            return 0;
    return 1;
}

/* Python's builtin max(a, b): a unless b > a. */
static inline double pymax(double a, double b) { return b > a ? b : a; }

/* sin t and cos t, computed once per instant: one right-hand side asks for them in the law,
 * in z1 and in omega (four calls of ~20 ns each, of ~12 in all), and the same t gives the
 * same values bit for bit. */
static inline void clock_at(Ctx *c, double t)
{
    if (!(t == c->clk_t)) { /* NaN: never remembered */
        c->sin_t = sin(t);
        c->cos_t = cos(t);
        c->clk_t = t;
    }
}

/* S_i(t) from the snapshot (nhfleet.agents.sampled.held_value). */
static void neighbour_sum(const Ctx *c, double t, int extrapolate, double S[NX])
{
    for (int i = 0; i < NX; ++i)
        S[i] = 0.0;
    for (Py_ssize_t j = 0; j < c->m; ++j) {
        const Neighbour *n = &c->nb[j];
        if (extrapolate) {
            double dt = t - n->td;
            if (c->horizon < dt)
                dt = c->horizon;
            for (int i = 0; i < NX; ++i)
                S[i] += n->w * (n->z[i] + n->zd[i] * dt);
        } else {
            for (int i = 0; i < NX; ++i)
                S[i] += n->w * n->z[i];
        }
    }
}

/* The law (17)/(22)/(27)/(31), nhfleet.agents.law.control_input, with the cancelling terms of
 * Remark 5. */
static void law(Ctx *c, double t, const double z[NX], const double S[NX], double u[3])
{
    clock_at(c, t);
    double w = c->rho * c->sin_t, wd = c->rho * c->cos_t;
    double g1 = c->g1, g2 = c->g2;
    double u1 = -(c->d * z[0] - S[0]) - c->p * z[0] + w;
    u[0] = u1;
    u[1] = -(c->d * z[3] - S[3]) - c->q * z[3] - g1 * wd * z[1] - g1 * w * u1 * z[3]
           + (g1 * g1) * (w * w) * u1 * z[1];
    u[2] = -(c->d * z[4] - S[4]) - c->k * z[4] - g2 * wd * z[2] - g2 * w * u1 * z[4]
           + (g2 * g2) * (w * w) * u1 * z[2];
}

/* The input in force at t for own state z: held, or the law on the extrapolated sum. */
static void input(Ctx *c, double t, const double z[NX], double u[3])
{
    if (c->hold == HOLD_FOH) {
        double S[NX];
        neighbour_sum(c, t, 1, S);
        law(c, t, z, S, u);
    } else {
        u[0] = c->u_held[0];
        u[1] = c->u_held[1];
        u[2] = c->u_held[2];
    }
}

/* z1, z2, z3 of Eq. (3)/(34): they do not involve the steering angles. */
static void z123(Ctx *c, double t, const double *x, double z[NX])
{
    double xb = x[0] - c->px, yb = x[1] - c->py, th = x[2];
    double ct = cos(th), st = sin(th);
    clock_at(c, t);
    z[0] = th - c->rho * (1.0 - c->cos_t);
    z[1] = xb * ct + yb * st;
    z[2] = xb * st - yb * ct;
}

/* z4, z5 from the steering chart: z4 = -z3 - 2 l_r A + gamma1 omega z2,
 * z5 = z2 - l_r B + gamma2 omega z3 (Eq. 3 with A, B as in the header). */
static void z45_ab(Ctx *c, double t, double A, double B, double z[NX])
{
    clock_at(c, t);
    double w = c->rho * c->sin_t;
    z[3] = -z[2] - 2.0 * c->l_r * A + c->g1 * w * z[1];
    z[4] = z[1] - c->l_r * B + c->g2 * w * z[2];
}

/* Beta-chart quantities of a plant state q = (x, y, theta, b1, b2). */
typedef struct {
    double s1, s2, s21, sp;    /* sin b1, sin b2, sin(b2 - b1), sin(b1 + b2) */
} Trig;

static void trig(const double *q, Trig *g)
{
    g->s1 = sin(q[3]);
    g->s2 = sin(q[4]);
    g->s21 = sin(q[4] - q[3]);
    g->sp = sin(q[3] + q[4]);
}

/* Eq. (3)/(34), nhfleet.agents.chained.q_to_z (inf/nan on sin(b2 - b1) = 0). */
static void q_to_z(Ctx *c, double t, const double *q, const Trig *g, double z[NX])
{
    clock_at(c, t);
    double w = c->rho * c->sin_t;
    z123(c, t, q, z);
    double A = g->s1 * g->s2 / g->s21;
    z[3] = -z[2] - 2.0 * c->l_r * A + c->g1 * w * z[1];
    z[4] = z[1] - c->l_r * g->sp / g->s21 + c->g2 * w * z[2];
}

/* nu = F(q)^{-1} u: the inverse of Eq. (3)'s feedback with the corrected u3
 * (nhfleet.agents.chained.u_to_nu; Cramer's rule on the 2x2 block, det -4 l_r^2 s1 s2 / s21^3). */
static void u_to_nu(const Ctx *c, const double *q, const Trig *g, const double z[NX],
                    const double u[3], double nu[3])
{
    double l_r = c->l_r, s1 = g->s1, s2 = g->s2, s21 = g->s21;
    double nu1 = u[0] / s21;
    double r2 = u[1] + nu1 * s21 * z[1] - l_r * nu1 * g->sp;
    double r3 = u[2] + nu1 * s21 * z[2] + 2.0 * l_r * nu1 * s1 * s2;
    double scale = (s21 * s21) / (4.0 * l_r * s1 * s2 * s21);
    nu[0] = nu1;
    nu[1] = scale * (2.0 * (s1 * s1) * r3 - sin(2.0 * q[3]) * r2);
    nu[2] = scale * (2.0 * (s2 * s2) * r3 - sin(2.0 * q[4]) * r2);
}

/* The plant (2), nhfleet.agents.plant.plant_rhs. */
static void plant(const Ctx *c, const double *q, const Trig *g, const double nu[3],
                  double *dq)
{
    double th = q[2], b1 = q[3], b2 = q[4], nu1 = nu[0], l_r = c->l_r;
    dq[0] = -l_r * nu1 * (g->s1 * sin(th + b2) + g->s2 * sin(th + b1));
    dq[1] = l_r * nu1 * (g->s1 * cos(th + b2) + g->s2 * cos(th + b1));
    dq[2] = nu1 * g->s21;
    dq[3] = nu[1];
    dq[4] = nu[2];
}

/* The plant in the steering chart (nhfleet.agents.plant_integrator module docstring):
 * theta' = u1, x' = -l_r u1 (B sin theta + 2 A cos theta), y' = l_r u1 (B cos theta -
 * 2 A sin theta), A' = (-u2 - u1 z2 + l_r u1 B) / (2 l_r), B' = (-u3 - u1 z3 - 2 l_r u1 A) / l_r. */
static void plant_ab(const Ctx *c, const double *x, const double z[NX], const double u[3],
                     double *dx)
{
    double th = x[2], A = x[3], B = x[4], l_r = c->l_r, u1 = u[0];
    double st = sin(th), ct = cos(th);
    dx[0] = -l_r * u1 * (B * st + 2.0 * A * ct);
    dx[1] = l_r * u1 * (B * ct - 2.0 * A * st);
    dx[2] = u1;
    dx[3] = (-u[1] - u1 * z[1] + l_r * u1 * B) / (2.0 * l_r);
    dx[4] = (-u[2] - u1 * z[2] - 2.0 * l_r * u1 * A) / l_r;
}

/* Right-hand side in the given chart; -1 when the evaluation budget is spent. */
static int rhs(Ctx *c, double t, const double *x, int chart, double *dx)
{
    double z[NX], u[3];
    if (c->budget >= 0 && c->nfev >= c->budget) {
        c->t_over = t;
        return -1;
    }
    c->nfev++;
    if (chart) {
        z123(c, t, x, z);
        z45_ab(c, t, x[3], x[4], z);
        input(c, t, z, u);
        plant_ab(c, x, z, u, dx);
        return 0;
    }
    Trig g;
    double nu[3];
    trig(x, &g);
    q_to_z(c, t, x, &g, z);
    input(c, t, z, u);
    u_to_nu(c, x, &g, z, u, nu);
    if (c->saturate) {
        for (int i = 0; i < 3; ++i) {
            if (!isfinite(nu[i]))
                nu[i] = 0.0;
            else if (nu[i] < -c->nu_lim[i])
                nu[i] = -c->nu_lim[i];
            else if (nu[i] > c->nu_lim[i])
                nu[i] = c->nu_lim[i];
        }
    }
    double mg = pymax(fabs(g.s21), fabs(g.s1 * g.s2));
    if (mg < c->probe)
        c->probe = mg;
    plant(c, x, &g, nu, dx);
    return 0;
}

/* ------------------------------------------------------------------------------------------
 * Charts (nhfleet.agents.plant_integrator: chart_to_q, _ab_of_beta, _switch, the events).
 */
static void chart_q(const double *x, int chart, const double k[2], double q[NX])
{
    memcpy(q, x, NX * sizeof(double));
    if (chart) {
        double A = x[3], B = x[4];
        q[3] = k[0] * M_PI + atan(2.0 * A / (1.0 + B));
        q[4] = k[1] * M_PI + atan(2.0 * A / (B - 1.0));
    }
}

static void chart_z(Ctx *c, double t, const double *x, int chart, const double k[2],
                    double z[NX])
{
    if (chart) {
        z123(c, t, x, z);
        z45_ab(c, t, x[3], x[4], z);
    } else {
        Trig g;
        trig(x, &g);
        q_to_z(c, t, x, &g, z);
        (void)k;
    }
}

static void margins_of(const double *q, double m[2])
{
    m[0] = fabs(sin(q[4] - q[3]));
    m[1] = fabs(sin(q[3]) * sin(q[4]));
}

static void track(const double *x, int chart, const double k[2], double mmin[2])
{
    double q[NX], m[2];
    chart_q(x, chart, k, q);
    margins_of(q, m);
    if (m[0] < mmin[0])
        mmin[0] = m[0];
    if (m[1] < mmin[1])
        mmin[1] = m[1];
}

/* Move across charts where the margins say so (with hysteresis); 1 if the chart changed. */
static int switch_chart(double *x, int *chart, double k[2], double delta)
{
    double q[NX], m[2];
    chart_q(x, *chart, k, q);
    margins_of(q, m);
    if (!*chart && pymax(m[0], m[1]) < delta * (1 + 1e-6)) {
        double s21 = sin(q[4] - q[3]);
        double A = sin(q[3]) * sin(q[4]) / s21, B = sin(q[3] + q[4]) / s21;
        k[0] = rint(q[3] / M_PI);
        k[1] = rint(q[4] / M_PI);
        x[3] = A;
        x[4] = B;
        *chart = 1;
        return 1;
    }
    if (*chart && m[0] > 2 * delta * (1 - 1e-6)) {
        x[3] = q[3];
        x[4] = q[4];
        *chart = 0;
        return 1;
    }
    return 0;
}

/* Entry (beta chart, falling): max(|sin(b2 - b1)|, |sin b1 sin b2|) - delta.
 * Exit (AB chart, rising): |sin(b2 - b1)| - 2 delta. */
static double event_fn(const double *x, int chart, double delta)
{
    if (chart) {
        double A = x[3], B = x[4];
        double b1 = atan(2.0 * A / (1.0 + B)), b2 = atan(2.0 * A / (B - 1.0));
        return fabs(sin(b2 - b1)) - 2.0 * delta;
    }
    double b1 = x[3], b2 = x[4];
    return pymax(fabs(sin(b2 - b1)), fabs(sin(b1) * sin(b2))) - delta;
}

/* ------------------------------------------------------------------------------------------
 * DOP853: one step, its error norm, its dense output, the initial step.
 */
static double rms(const double *v)
{
    double s = 0.0;
    for (int i = 0; i < NX; ++i)
        s += v[i] * v[i];
    return sqrt(s / NX);
}

/* K[0] = f(t, y) on entry; fills K[1..12] (K[12] = f(t + h, y_new)). */
static int rk_step(Ctx *c, double t, const double *y, int chart, double h,
                   double K[16][NX], double *y_new)
{
    double ys[NX];
    for (int s = 1; s < N_STAGES; ++s) {
        for (int i = 0; i < NX; ++i) {
            double acc = 0.0;
            for (int j = 0; j < s; ++j)
                acc += RK_A[s][j] * K[j][i];
            ys[i] = y[i] + acc * h;
        }
        if (rhs(c, t + RK_C[s] * h, ys, chart, K[s]))
            return -1;
    }
    for (int i = 0; i < NX; ++i) {
        double acc = 0.0;
        for (int j = 0; j < N_STAGES; ++j)
            acc += RK_A[N_STAGES][j] * K[j][i];
        y_new[i] = y[i] + h * acc;
    }
    return rhs(c, t + h, y_new, chart, K[N_STAGES]);
}

/* The 5th-order error estimate corrected by the 3rd-order one (Hairer's DOP853). */
static double error_norm(double K[16][NX], double h, const double *y, const double *y_new,
                         const Opts *o)
{
    double e5 = 0.0, e3 = 0.0;
    for (int i = 0; i < NX; ++i) {
        double scale = o->atol + fmax(fabs(y[i]), fabs(y_new[i])) * o->rtol;
        double a5 = 0.0, a3 = 0.0;
        for (int j = 0; j < N_STAGES; ++j) {
            a5 += K[j][i] * RK_E5[j];
            a3 += K[j][i] * RK_E3[j];
        }
        a5 /= scale;
        a3 /= scale;
        e5 += a5 * a5;
        e3 += a3 * a3;
    }
    if (e5 == 0.0 && e3 == 0.0)
        return 0.0;
    return fabs(h) * e5 / sqrt((e5 + 0.01 * e3) * NX);
}

/* The 7th-order continuous extension on [t, t + h]: three more stages, then
 * y(t + s h) = y + s (F0 + (1 - s)(F1 + s (F2 + (1 - s)(F3 + s (F4 + (1 - s)(F5 + s F6)))))). */
static int dense(Ctx *c, double t, const double *y, int chart, double h, double K[16][NX],
                 const double *y_new, double F[7][NX])
{
    double ys[NX];
    for (int s = N_STAGES + 1; s < 16; ++s) {
        for (int i = 0; i < NX; ++i) {
            double acc = 0.0;
            for (int j = 0; j < s; ++j)
                acc += RK_A[s][j] * K[j][i];
            ys[i] = y[i] + acc * h;
        }
        if (rhs(c, t + RK_C[s] * h, ys, chart, K[s]))
            return -1;
    }
    for (int i = 0; i < NX; ++i) {
        double dy = y_new[i] - y[i];
        F[0][i] = dy;
        F[1][i] = h * K[0][i] - dy;
        F[2][i] = 2.0 * dy - h * (K[N_STAGES][i] + K[0][i]);
        for (int r = 0; r < 4; ++r) {
            double acc = 0.0;
            for (int j = 0; j < 16; ++j)
                acc += RK_D[r][j] * K[j][i];
            F[3 + r][i] = h * acc;
        }
    }
    return 0;
}

static void dense_eval(double F[7][NX], const double *y, double s, double *out)
{
    for (int i = 0; i < NX; ++i) {
        double v = 0.0;
        for (int r = 6; r >= 0; --r) {
            v += F[r][i];
            v *= ((6 - r) % 2 == 0) ? s : 1.0 - s;
        }
        out[i] = y[i] + v;
    }
}

typedef struct {
    double (*F)[NX];
    const double *y;
    double t, h, delta;
    int chart;
} EventArgs;

static double event_at(const EventArgs *e, double tt)
{
    double yy[NX];
    dense_eval(e->F, e->y, (tt - e->t) / e->h, yy);
    return event_fn(yy, e->chart, e->delta);
}

/* Brent's method (R. P. Brent, Algorithms for Minimization without Derivatives, 1973,
 * ch. 4) on a bracket [a, b] with fa, fb of opposite signs (or zero). */
static double brent(const EventArgs *e, double a, double b, double fa, double fb)
{
    const double xtol = 4 * DBL_EPSILON, rtol = 4 * DBL_EPSILON;
    if (fa == 0.0)
        return a;
    if (fb == 0.0)
        return b;
    double c = a, fc = fa, d = b - a, ee = d;
    for (int it = 0; it < 200; ++it) {
        if ((fb > 0 && fc > 0) || (fb < 0 && fc < 0)) {
            c = a;
            fc = fa;
            d = ee = b - a;
        }
        if (fabs(fc) < fabs(fb)) {
            a = b; b = c; c = a;
            fa = fb; fb = fc; fc = fa;
        }
        double tol = 0.5 * (xtol + rtol * fabs(b));
        double mid = 0.5 * (c - b);
        if (fabs(mid) <= tol || fb == 0.0)
            return b;
        if (fabs(ee) >= tol && fabs(fa) > fabs(fb)) {
            double s = fb / fa, p, q;
            if (a == c) {
                p = 2.0 * mid * s;
                q = 1.0 - s;
            } else {
                double qq = fa / fc, r = fb / fc;
                p = s * (2.0 * mid * qq * (qq - r) - (b - a) * (r - 1.0));
                q = (qq - 1.0) * (r - 1.0) * (s - 1.0);
            }
            if (p > 0)
                q = -q;
            else
                p = -p;
            if (2.0 * p < fmin(3.0 * mid * q - fabs(tol * q), fabs(ee * q))) {
                ee = d;
                d = p / q;
            } else {
                d = mid;
                ee = d;
            }
        } else {
            d = mid;
            ee = d;
        }
        a = b;
        fa = fb;
        b += fabs(d) > tol ? d : (mid > 0 ? tol : -tol);
        fb = event_at(e, b);
    }
    return b;
}

/* Hairer, Norsett & Wanner (1993), Sec. II.4: the starting step; < 0 on budget. */
static double initial_step(Ctx *c, double t0, const double *y0, int chart, const double *f0,
                           double t1, const Opts *o)
{
    double interval = fabs(t1 - t0), a[NX], b[NX], y1[NX], f1[NX];
    if (interval == 0.0)
        return 0.0;
    for (int i = 0; i < NX; ++i) {
        double scale = o->atol + fabs(y0[i]) * o->rtol;
        a[i] = y0[i] / scale;
        b[i] = f0[i] / scale;
    }
    double d0 = rms(a), d1 = rms(b), h0;
    if (d0 < 1e-5 || d1 < 1e-5)
        h0 = 1e-6;
    else
        h0 = 0.01 * d0 / d1;
    if (h0 > interval)
        h0 = interval;
    for (int i = 0; i < NX; ++i)
        y1[i] = y0[i] + h0 * f0[i];
    if (rhs(c, t0 + h0, y1, chart, f1))
        return -1.0;
    for (int i = 0; i < NX; ++i)
        a[i] = (f1[i] - f0[i]) / (o->atol + fabs(y0[i]) * o->rtol);
    double d2 = rms(a) / h0, h1;
    if (d1 <= 1e-15 && d2 <= 1e-15)
        h1 = pymax(1e-6, h0 * 1e-3);
    else
        h1 = pow(0.01 / pymax(d1, d2), 1.0 / 8.0);
    double h = 100 * h0;
    if (h1 < h) h = h1;
    if (interval < h) h = interval;
    if (o->max_step < h) h = o->max_step;
    return h;
}

/* ------------------------------------------------------------------------------------------
 * Integration over [t0, t1] in charts with events (nhfleet.agents.plant_integrator.integrate_plant
 * for one robot); the state (x, chart, k) is updated in place.
 */
static int integrate(Ctx *c, double t0, double t1, double *x, int *chart, double k[2],
                     const Opts *o, Res *r)
{
    const double safety = 0.9, min_factor = 0.2, max_factor = 10.0, expo = -1.0 / 8.0;
    double K[16][NX], y_new[NX], F[7][NX];
    double t = t0;
    r->status = ST_OK;
    r->t_fail = t0;
    if (o->events)
        switch_chart(x, chart, k, o->delta);
    for (long segment = 0; t < t1; ++segment) {
        int ch = *chart;
        if (segment > MAX_SEGMENTS) {
            r->status = ST_STEP_TOO_SMALL;
            r->t_fail = t;
            return r->status;
        }
        if (rhs(c, t, x, ch, K[0]))
            goto over_budget;
        if (!finite_n(K[0], NX) || !finite_n(x, NX)) {
            r->status = ST_NONFINITE;
            r->t_fail = t;
            return r->status;
        }
        double h_abs = initial_step(c, t, x, ch, K[0], t1, o);
        if (h_abs < 0)
            goto over_budget;
        if (!isfinite(h_abs)) {
            r->status = ST_NONFINITE;
            r->t_fail = t;
            return r->status;
        }
        double g = o->events ? event_fn(x, ch, o->delta) : 0.0;
        track(x, ch, k, r->mmin);
        int switched = 0;
        while (!switched && t < t1) {
            double min_step = 10.0 * (nextafter(t, INFINITY) - t);
            double ha = h_abs > o->max_step ? o->max_step
                        : (h_abs < min_step ? min_step : h_abs);
            double h = 0.0, t_new = t;
            int rejected = 0;
            for (;;) {
                if (!(ha >= min_step)) { /* also catches a NaN step */
                    r->status = isfinite(ha) ? ST_STEP_TOO_SMALL : ST_NONFINITE;
                    r->t_fail = t;
                    return r->status;
                }
                t_new = t + ha;
                if (t_new > t1)
                    t_new = t1;
                h = t_new - t;
                ha = fabs(h);
                c->probe = INFINITY;
                if (rk_step(c, t, x, ch, h, K, y_new))
                    goto over_budget;
                double err = error_norm(K, h, x, y_new, o);
                if (o->events && !ch && c->probe < o->delta && ha > PROBE_H_MIN
                    && event_fn(y_new, 0, o->delta) > 0) {
                    /* a stage probed the neighbourhood of the blow-up point but the step
                     * ends outside it: it may have stepped across; bisect */
                    ha *= 0.5;
                    rejected = 1;
                    continue;
                }
                if (err < 1.0) {
                    double factor = err == 0.0 ? max_factor
                                    : fmin(max_factor, safety * pow(err, expo));
                    if (rejected && factor > 1.0)
                        factor = 1.0;
                    ha *= factor;
                    break;
                }
                ha *= fmax(min_factor, safety * pow(err, expo));
                rejected = 1;
            }
            h_abs = ha;
            if (o->events) {
                double gn = event_fn(y_new, ch, o->delta);
                int hit = ch ? (g <= 0 && gn >= 0) : (g >= 0 && gn <= 0);
                if (hit) {
                    if (dense(c, t, x, ch, h, K, y_new, F))
                        goto over_budget;
                    EventArgs e = {F, x, t, h, o->delta, ch};
                    double fa = event_at(&e, t), fb = event_at(&e, t_new);
                    double te;
                    if ((fa > 0 && fb > 0) || (fa < 0 && fb < 0))
                        te = t_new; /* the interpolant disagrees with the end point */
                    else
                        te = brent(&e, t, t_new, fa, fb);
                    double ye[NX];
                    dense_eval(F, x, (te - t) / h, ye);
                    memcpy(x, ye, sizeof ye);
                    t = te;
                    track(x, ch, k, r->mmin);
                    switch_chart(x, chart, k, o->delta);
                    r->switches++;
                    if (*chart && fabs(x[3]) > A_MAX) {
                        r->status = ST_SINGULAR;
                        r->t_fail = t;
                        return r->status;
                    }
                    switched = 1;
                    break;
                }
                g = gn;
            }
            t = t_new;
            memcpy(x, y_new, sizeof y_new);
            memcpy(K[0], K[N_STAGES], sizeof K[0]);
            track(x, ch, k, r->mmin);
        }
    }
    return ST_OK;
over_budget:
    r->status = ST_BUDGET;
    r->t_fail = c->t_over;
    return r->status;
}

/* ------------------------------------------------------------------------------------------
 * Python interface.
 */
typedef struct {
    Py_buffer view;
    int held;
} Buf;

static void buf_release(Buf *b)
{
    if (b->held) {
        PyBuffer_Release(&b->view);
        b->held = 0;
    }
}

/* obj's C-contiguous float64 buffer into b: its item count, -1 if its items are not float64
   (the buffer held), -2 if obj has no such buffer (an exception set, nothing held). */
static Py_ssize_t f64_buffer(PyObject *obj, int writable, Buf *b)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &b->view, flags) < 0)
        return -2;
    b->held = 1;
    const char *f = b->view.format;
    return b->view.itemsize == 8 && (!f || strcmp(f, "d") == 0 || strcmp(f, "<d") == 0
                                     || strcmp(f, "=d") == 0) ? b->view.len / 8 : -1;
}

/* A C-contiguous float64 buffer of exactly n items. */
static double *dbuf(PyObject *obj, Py_ssize_t n, int writable, const char *what, Buf *b)
{
    Py_ssize_t count = f64_buffer(obj, writable, b);
    if (count == -2)
        return NULL;
    if (count != n) {
        PyErr_Format(PyExc_ValueError, "%s must be %zd float64 values (C order)", what, n);
        buf_release(b);
        return NULL;
    }
    return (double *)b->view.buf;
}

/* A C-contiguous float64 buffer of whole rows of ``row`` items; their count in *rows. */
static double *dbuf_rows(PyObject *obj, Py_ssize_t row, int writable, const char *what,
                         Buf *b, Py_ssize_t *rows)
{
    Py_ssize_t count = f64_buffer(obj, writable, b);
    if (count == -2)
        return NULL;
    if (count < 0 || count % row != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be rows of %zd float64 values (C order)", what,
                     row);
        buf_release(b);
        return NULL;
    }
    *rows = count / row;
    return (double *)b->view.buf;
}

/* obj as a fast sequence of exactly n items (a new reference), or NULL with ValueError
 * what (a tuple the Python side builds: one of the wrong size is a caller's error). */
static PyObject *fixed_items(PyObject *obj, Py_ssize_t n, const char *what)
{
    PyObject *f = PySequence_Fast(obj, what);
    if (f && PySequence_Fast_GET_SIZE(f) != n) {
        PyErr_SetString(PyExc_ValueError, what);
        Py_DECREF(f);
        return NULL;
    }
    return f;
}

static int read_floats(PyObject *seq, double *dst, Py_ssize_t n, const char *what)
{
    PyObject *fast = PySequence_Fast(seq, what);
    if (!fast)
        return -1;
    if (PySequence_Fast_GET_SIZE(fast) != n) {
        PyErr_Format(PyExc_ValueError, "%s must have %zd entries", what, n);
        Py_DECREF(fast);
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t i = 0; i < n; ++i) {
        dst[i] = PyFloat_AsDouble(items[i]);
        if (dst[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(fast);
            return -1;
        }
    }
    Py_DECREF(fast);
    return 0;
}

/* neighbours: a sequence of (weight, z (5), zdot (5), td). Returns the count or -1;
 * *heap is set when the array had to be allocated. */
#define NB_STACK 16
static Py_ssize_t read_neighbours(PyObject *seq, Neighbour *stack, Neighbour **out,
                                  int *heap)
{
    *heap = 0;
    *out = stack;
    PyObject *fast = PySequence_Fast(seq, "neighbours must be a sequence");
    if (!fast)
        return -1;
    Py_ssize_t m = PySequence_Fast_GET_SIZE(fast);
    Neighbour *nb = stack;
    if (m > NB_STACK) {
        nb = PyMem_Malloc((size_t)m * sizeof(Neighbour));
        if (!nb) {
            Py_DECREF(fast);
            PyErr_NoMemory();
            return -1;
        }
        *heap = 1;
    }
    *out = nb;
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t j = 0; j < m; ++j) {
        PyObject *it = fixed_items(items[j], 4, "a neighbour must be (w, z, zdot, td)");
        if (!it)
            goto fail;
        PyObject **f = PySequence_Fast_ITEMS(it);
        nb[j].w = PyFloat_AsDouble(f[0]);
        nb[j].td = PyFloat_AsDouble(f[3]);
        if (PyErr_Occurred()
            || read_floats(f[1], nb[j].z, NX, "a neighbour's z must have 5 entries")
            || read_floats(f[2], nb[j].zd, NX, "a neighbour's zdot must have 5 entries")) {
            Py_DECREF(it);
            goto fail;
        }
        Py_DECREF(it);
    }
    Py_DECREF(fast);
    return m;
fail:
    Py_DECREF(fast);
    if (*heap)
        PyMem_Free(nb);
    *heap = 0;
    return -1;
}

static void ctx_init(Ctx *c, const double *P, const Neighbour *nb, Py_ssize_t m)
{
    memset(c, 0, sizeof *c);
    c->l_r = P[P_LR];
    c->rho = P[P_RHO];
    c->g1 = P[P_G1];
    c->g2 = P[P_G2];
    c->d = P[P_DEGREE];
    c->p = P[P_P];
    c->q = P[P_Q];
    c->k = P[P_K];
    c->px = P[P_PX];
    c->py = P[P_PY];
    c->hold = (int)P[P_HOLD];
    c->horizon = P[P_HORIZON];
    c->m = m;
    c->nb = nb;
    c->nu_lim[0] = P[P_NU1];
    c->nu_lim[1] = P[P_NU2];
    c->nu_lim[2] = P[P_NU3];
    c->budget = P[P_MAX_NFEV] < 0 ? -1 : (long)P[P_MAX_NFEV];
    c->probe = INFINITY;
    c->clk_t = NAN;
}

/* The zoh input of the period: the law at t0 on the state at t0 and the held values. */
static void hold_input(Ctx *c, const double *P, double t0, const double *x, int chart,
                       const double k[2])
{
    if (c->hold == HOLD_GIVEN) {
        c->u_held[0] = P[P_U1];
        c->u_held[1] = P[P_U2];
        c->u_held[2] = P[P_U3];
    } else if (c->hold == HOLD_ZOH) {
        double z0[NX], S[NX];
        chart_z(c, t0, x, chart, k, z0);
        neighbour_sum(c, t0, 0, S);
        law(c, t0, z0, S, c->u_held);
    }
}

typedef struct {
    PyObject *params, *x, *k, *nbs, *out;
    int chart;
    double t0, t1;
    Buf bp, bx, bk, bo;
    Neighbour stack[NB_STACK];
    Neighbour *nb;
    int heap;
    Py_ssize_t m;
    double *P, *X, *Kk, *O;
} Call;

static void call_release(Call *a)
{
    buf_release(&a->bp);
    buf_release(&a->bx);
    buf_release(&a->bk);
    buf_release(&a->bo);
    if (a->heap)
        PyMem_Free(a->nb);
    a->heap = 0;
}

/* (params, x, chart, k, t0, t1, neighbours, out) */
static int call_parse(PyObject *args, Call *a, Py_ssize_t nout)
{
    memset(a, 0, sizeof *a);
    if (!PyArg_ParseTuple(args, "OOpOddOO", &a->params, &a->x, &a->chart, &a->k, &a->t0,
                          &a->t1, &a->nbs, &a->out))
        return -1;
    if (!(a->P = dbuf(a->params, P_COUNT, 0, "params", &a->bp))
        || !(a->X = dbuf(a->x, NX, 0, "x", &a->bx))
        || !(a->Kk = dbuf(a->k, 2, 0, "k", &a->bk))
        || !(a->O = dbuf(a->out, nout, 1, "out", &a->bo))) {
        call_release(a);
        return -1;
    }
    a->m = read_neighbours(a->nbs, a->stack, &a->nb, &a->heap);
    if (a->m < 0) {
        call_release(a);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(step_doc,
"step(params, x, chart, k, t0, t1, neighbours, out) -> bool\n\n"
"One robot's control period with the saturated fallback; see nhfleet.agents.cstep.CompiledStep.");

/* One period [t0, t1] from the state (X, chart_in, Kk) with the neighbours' snapshot nb:
 * every output in O (O_COUNT values); returns whether it was ok (no failure, nothing
 * non-finite). What step() and round() share. */
static int period(const double *P, const Neighbour *nb, Py_ssize_t m, const double *X,
                  int chart_in, const double *Kk, double t0, double t1, double *O)
{
    Ctx c;
    ctx_init(&c, P, nb, m);
    double x[NX], k[2], x_old[NX], k_old[2], q_old[NX];
    int chart = chart_in, chart_old = chart_in;
    memcpy(x, X, sizeof x);
    k[0] = Kk[0];
    k[1] = Kk[1];
    memcpy(x_old, x, sizeof x);
    memcpy(k_old, k, sizeof k);
    chart_q(x_old, chart_old, k_old, q_old);
    hold_input(&c, P, t0, x, chart, k);

    Res r = {0};
    margins_of(q_old, r.mmin);
    Opts o = {P[P_RTOL], P[P_ATOL], P[P_DELTA], P[P_MAX_STEP], 1};
    integrate(&c, t0, t1, x, &chart, k, &o, &r);
    long nfev_main = c.nfev;
    int held = 0, sat_status = ST_OK;
    double sat_t = t0;
    O[O_NFEV_FAIL] = (double)nfev_main;
    if (r.status != ST_OK) {
        /* the saturated fallback, from the plant state at t0, in the beta chart */
        Res rs = {0};
        Opts os = {P[P_SAT_RTOL], P[P_SAT_ATOL], P[P_DELTA], (t1 - t0) / 8.0, 0};
        memcpy(x, q_old, sizeof x);
        chart = 0;
        k[0] = k[1] = 0.0;
        c.nfev = 0;
        c.saturate = 1;
        rs.mmin[0] = rs.mmin[1] = INFINITY;
        integrate(&c, t0, t1, x, &chart, k, &os, &rs);
        sat_status = rs.status;
        sat_t = rs.t_fail;
        if (sat_status != ST_OK || !finite_n(x, NX)) {
            held = 1;
            if (sat_status == ST_OK)
                sat_status = ST_NONFINITE;
            memcpy(x, q_old, sizeof x);
        }
        c.saturate = 0;
        double m[2];
        margins_of(x, m);
        if (m[0] < r.mmin[0])
            r.mmin[0] = m[0];
        if (m[1] < r.mmin[1])
            r.mmin[1] = m[1];
    }
    long nfev_sat = r.status != ST_OK ? c.nfev : 0;

    double z[NX], q[NX], u[3], zdot[NX], nu[3];
    int nonfinite_state = 0, nonfinite_input = 0;
    chart_z(&c, t1, x, chart, k, z);
    chart_q(x, chart, k, q);
    if (!finite_n(q, NX) || !finite_n(z, NX)) {
        nonfinite_state = 1; /* never keep a non-finite state: hold the last finite one */
        memcpy(x, x_old, sizeof x);
        memcpy(k, k_old, sizeof k);
        chart = chart_old;
        chart_z(&c, t1, x, chart, k, z);
        chart_q(x, chart, k, q);
    }
    input(&c, t1, z, u);
    {
        /* Eq. (4) */
        clock_at(&c, t1);
        double w = c.rho * c.sin_t, wd = c.rho * c.cos_t, g1 = c.g1, g2 = c.g2, u1 = u[0];
        zdot[0] = u1 - w;
        zdot[1] = -g1 * z[1] * (w * w) + w * z[3] + (u1 - w) * (z[3] - g1 * w * z[1]);
        zdot[2] = -g2 * z[2] * (w * w) + w * z[4] + (u1 - w) * (z[4] - g2 * w * z[2]);
        zdot[3] = u[1] + g1 * wd * z[1] + g1 * w * u1 * z[3] - (g1 * g1) * (w * w) * u1 * z[1];
        zdot[4] = u[2] + g2 * wd * z[2] + g2 * w * u1 * z[4] - (g2 * g2) * (w * w) * u1 * z[2];
    }
    if (!finite_n(u, 3) || !finite_n(zdot, NX)) {
        nonfinite_input = 1; /* a neighbour must not extrapolate with it */
        memset(u, 0, sizeof u);
        memset(zdot, 0, sizeof zdot);
    }
    {
        Trig g;
        double zq[NX];
        trig(q, &g);
        q_to_z(&c, t1, q, &g, zq); /* u_to_nu's z is the beta-chart one, as in Python */
        u_to_nu(&c, q, &g, zq, u, nu);
    }
    memcpy(O + O_X, x, sizeof x);
    O[O_CHART] = chart;
    O[O_K] = k[0];
    O[O_K + 1] = k[1];
    memcpy(O + O_Z, z, sizeof z);
    memcpy(O + O_Q, q, sizeof q);
    memcpy(O + O_U, u, sizeof u);
    memcpy(O + O_ZDOT, zdot, sizeof zdot);
    memcpy(O + O_NU, nu, sizeof nu);
    margins_of(q, O + O_MARGINS);
    O[O_MMIN] = r.mmin[0];
    O[O_MMIN + 1] = r.mmin[1];
    O[O_NFEV] = (double)(nfev_main + nfev_sat);
    O[O_STATUS] = r.status;
    O[O_T_FAIL] = r.t_fail;
    O[O_SAT_STATUS] = sat_status;
    O[O_SAT_T_FAIL] = sat_t;
    O[O_HELD] = held;
    O[O_NONFINITE_STATE] = nonfinite_state;
    O[O_NONFINITE_INPUT] = nonfinite_input;
    O[O_SWITCHES] = (double)r.switches;
    O[O_NFEV_MAIN] = (double)nfev_main;
    O[O_NFEV_SAT] = (double)nfev_sat;
    return r.status == ST_OK && !nonfinite_state && !nonfinite_input;
}

static PyObject *py_step(PyObject *self, PyObject *args)
{
    Call a;
    (void)self;
    if (call_parse(args, &a, O_COUNT) < 0)
        return NULL;
    int ok = period(a.P, a.nb, a.m, a.X, a.chart, a.Kk, a.t0, a.t1, a.O);
    call_release(&a);
    return PyBool_FromLong(ok);
}

/* ------------------------------------------------------------------------------------------
 * A lockstep round: periods k0 .. k0 + n - 1 in one call, each in-neighbour's samples
 * made usable at each period start as nhfleet.agents.held.NeighbourLink.advance does, the
 * period's bookkeeping as SampledAgent.step's (nhfleet.agents.sampled), then period().
 */
#define TIME_EPS 1e-9
/* a row of a block of deliveries (nhfleet.net.bundle_rows) */
#define BLOCK_ROW 14

typedef struct {
    double td, t, n, seq, z[NX], zd[NX];   /* n: a pending row's arrival count */
} Smp;

typedef struct {
    double w;
    int has_cur;
    Smp cur;
    Py_ssize_t cur_idx;        /* -1: the sample current before the round */
    Smp *pend;                 /* sorted by (td, t, arrival) */
    Py_ssize_t np, next;
} RLink;

/* (td, t, seq, z (5), zdot (5)) */
/* A sample: (td, t, seq, z, zdot), or a pending row (td, t, n, seq, z, zdot) of
   nhfleet.agents.held.NeighbourLink.pending as it is (n, its arrival count, unused). */
static int read_smp(PyObject *obj, Smp *s)
{
    PyObject *f = PySequence_Fast(obj, "a sample must be a sequence");
    if (!f)
        return -1;
    Py_ssize_t size = PySequence_Fast_GET_SIZE(f);
    if (size != 5 && size != 6) {
        PyErr_SetString(PyExc_ValueError,
                        "a sample must be (td, t, seq, z, zdot) or (td, t, n, seq, z, zdot)");
        Py_DECREF(f);
        return -1;
    }
    PyObject **it = PySequence_Fast_ITEMS(f);
    Py_ssize_t o = size - 5; /* a row's n: its arrival count */
    s->td = PyFloat_AsDouble(it[0]);
    s->t = PyFloat_AsDouble(it[1]);
    s->n = o ? PyFloat_AsDouble(it[2]) : 0.0;
    s->seq = PyFloat_AsDouble(it[2 + o]);
    int bad = PyErr_Occurred() != NULL
              || read_floats(it[3 + o], s->z, NX, "a sample's z must have 5 entries")
              || read_floats(it[4 + o], s->zd, NX, "a sample's zdot must have 5 entries");
    Py_DECREF(f);
    return bad ? -1 : 0;
}

static void rlinks_free(RLink *L, Py_ssize_t nl)
{
    if (!L)
        return;
    for (Py_ssize_t l = 0; l < nl; ++l)
        PyMem_Free(L[l].pend);
    PyMem_Free(L);
}

/* the order of NeighbourLink.pending's rows: (td, t, n) */
static int smp_cmp(const void *a, const void *b)
{
    const Smp *x = a, *y = b;
    if (x->td != y->td)
        return x->td < y->td ? -1 : 1;
    if (x->t != y->t)
        return x->t < y->t ? -1 : 1;
    return (x->n > y->n) - (x->n < y->n);
}

/* Block rows (nhfleet.net.bundle_rows: link, td, t, seq, z, zdot) of link l appended to its
   pending ones, each numbered on from received[l] as NeighbourLink.add_fields numbers them,
   the whole sorted as sorted() sorts the rows; received[l] counts them in. */
static int add_block(RLink *r, Py_ssize_t l, const double *block, Py_ssize_t m,
                     double *received)
{
    Py_ssize_t c = 0;
    for (Py_ssize_t i = 0; i < m; ++i)
        c += block[i * BLOCK_ROW] == (double)l;
    if (!c)
        return 0;
    Smp *pend = PyMem_Realloc(r->pend, (size_t)(r->np + c) * sizeof(Smp));
    if (!pend) {
        PyErr_NoMemory();
        return -1;
    }
    r->pend = pend;
    int sorted = r->np == 0;
    for (Py_ssize_t i = 0; i < m; ++i) {
        const double *b = block + i * BLOCK_ROW;
        if (b[0] != (double)l)
            continue;
        Smp *s = &pend[r->np];
        s->td = b[1];
        s->t = b[2];
        s->seq = b[3];
        s->n = received[l]++;
        memcpy(s->z, b + 4, sizeof s->z);
        memcpy(s->zd, b + 4 + NX, sizeof s->zd);
        if (r->np && smp_cmp(&pend[r->np - 1], s) > 0)
            sorted = 0;
        r->np++;
    }
    if (!sorted)
        qsort(r->pend, (size_t)r->np, sizeof(Smp), smp_cmp);
    return 0;
}

/* links: a sequence of (weight, current sample or None, pending samples sorted). */
static RLink *read_rlinks(PyObject *seq, Py_ssize_t *nl)
{
    PyObject *fast = PySequence_Fast(seq, "links must be a sequence");
    if (!fast)
        return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    RLink *L = PyMem_Calloc((size_t)(n ? n : 1), sizeof(RLink));
    if (!L) {
        Py_DECREF(fast);
        PyErr_NoMemory();
        return NULL;
    }
    PyObject **items = PySequence_Fast_ITEMS(fast);
    for (Py_ssize_t l = 0; l < n; ++l) {
        PyObject *it = fixed_items(items[l], 3, "a link must be (w, current, pending)");
        if (!it)
            goto fail;
        PyObject **f = PySequence_Fast_ITEMS(it);
        L[l].w = PyFloat_AsDouble(f[0]);
        L[l].cur_idx = -1;
        L[l].has_cur = f[1] != Py_None;
        int bad = PyErr_Occurred() != NULL || (L[l].has_cur && read_smp(f[1], &L[l].cur));
        PyObject *pend = bad ? NULL : PySequence_Fast(f[2], "pending must be a sequence");
        if (!pend) {
            Py_DECREF(it);
            goto fail;
        }
        Py_ssize_t np = PySequence_Fast_GET_SIZE(pend);
        L[l].pend = PyMem_Malloc((size_t)(np ? np : 1) * sizeof(Smp));
        if (!L[l].pend) {
            PyErr_NoMemory();
            Py_DECREF(pend);
            Py_DECREF(it);
            goto fail;
        }
        L[l].np = np;
        PyObject **ps = PySequence_Fast_ITEMS(pend);
        for (Py_ssize_t i = 0; i < np; ++i) {
            if (read_smp(ps[i], &L[l].pend[i])) {
                Py_DECREF(pend);
                Py_DECREF(it);
                goto fail;
            }
        }
        Py_DECREF(pend);
        Py_DECREF(it);
    }
    Py_DECREF(fast);
    *nl = n;
    return L;
fail:
    Py_DECREF(fast);
    rlinks_free(L, n);
    return NULL;
}

PyDoc_STRVAR(round_doc,
"round(params, x, chart, k, k0, h, n, horizon, links, out, aux[, block, received, merged])\n"
"-> (done, why)\n\n"
"Periods k0 .. k0 + n - 1 of one robot (t_k = k h), each as step() integrates it; see\n"
"nhfleet.agents.cstep.CompiledStep.round. out: n rows of step()'s outputs; aux: per\n"
"period (deferred, noncausal, stale count, a stale flag per link), then per link (the\n"
"index of its current sample: -1 the one before the round, else in its pending; the\n"
"count of pending samples made usable). why: 0 every period ok, 1 period done - 1 was\n"
"not, 2 stopped before period done: a link with no usable sample.\n"
"block: rows of deliveries (link, td, t, seq, z, zdot) added to the links' pending ones\n"
"first, numbered on from received (each link's count, updated); merged: each link's\n"
"pending rows then, (td, t, n, seq, z, zdot), link after link (what the indices index).");

static PyObject *py_round(PyObject *self, PyObject *args)
{
    PyObject *params, *xo, *ko, *links, *out, *auxo, *blocko = Py_None, *recvo = Py_None,
             *mergedo = Py_None;
    int chart;
    Py_ssize_t k0, n;
    double h, horizon;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOpOndndOOO|OOO", &params, &xo, &chart, &ko, &k0, &h, &n,
                          &horizon, &links, &out, &auxo, &blocko, &recvo, &mergedo))
        return NULL;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "n must be >= 0");
        return NULL;
    }
    Buf bp = {0}, bx = {0}, bk = {0}, bo = {0}, ba = {0}, bb = {0}, br = {0}, bm = {0};
    Py_ssize_t nl = 0, m = 0, nm = 0;
    RLink *L = NULL;
    Neighbour *nb = NULL;
    PyObject *result = NULL;
    const double *P, *X0, *K0, *B = NULL;
    double *O, *A, *R = NULL, *M = NULL;
    if (!(P = dbuf(params, P_COUNT, 0, "params", &bp)) || !(X0 = dbuf(xo, NX, 0, "x", &bx))
        || !(K0 = dbuf(ko, 2, 0, "k", &bk)) || !(L = read_rlinks(links, &nl))
        || !(O = dbuf(out, n * O_COUNT, 1, "out", &bo))
        || !(A = dbuf(auxo, n * (3 + nl) + 2 * nl, 1, "aux", &ba)))
        goto done;
    if (blocko != Py_None) {
        if (!(B = dbuf_rows(blocko, BLOCK_ROW, 0, "block", &bb, &m))
            || !(R = dbuf(recvo, nl, 1, "received", &br)))
            goto done;
        for (Py_ssize_t l = 0; l < nl; ++l)
            if (add_block(&L[l], l, B, m, R) < 0)
                goto done;
    }
    if (mergedo != Py_None) {
        Py_ssize_t want = 0;
        for (Py_ssize_t l = 0; l < nl; ++l)
            want += L[l].np;
        if (!(M = dbuf_rows(mergedo, BLOCK_ROW, 1, "merged", &bm, &nm)))
            goto done;
        if (nm != want) {
            PyErr_Format(PyExc_ValueError, "merged must have %zd rows (the links' pending "
                         "ones and the block's), not %zd", want, nm);
            goto done;
        }
        for (Py_ssize_t l = 0, o = 0; l < nl; ++l)
            for (Py_ssize_t i = 0; i < L[l].np; ++i, ++o) {
                const Smp *sm = &L[l].pend[i];
                double *row = M + o * BLOCK_ROW;
                row[0] = sm->td;
                row[1] = sm->t;
                row[2] = sm->n;
                row[3] = sm->seq;
                memcpy(row + 4, sm->z, sizeof sm->z);
                memcpy(row + 4 + NX, sm->zd, sizeof sm->zd);
            }
    }
    nb = PyMem_Malloc((size_t)(nl ? nl : 1) * sizeof(Neighbour));
    if (!nb) {
        PyErr_NoMemory();
        goto done;
    }
    double x[NX], kk[2];
    memcpy(x, X0, sizeof x);
    kk[0] = K0[0];
    kk[1] = K0[1];
    Py_ssize_t p = 0;
    int why = 0;
    for (; p < n; ++p) {
        double t0 = (double)(k0 + p) * h, t1 = (double)(k0 + p + 1) * h;
        double *row = O + p * O_COUNT, *flags = A + p * (3 + nl);
        double soon = t0 + TIME_EPS, old_by = horizon + TIME_EPS;
        int deferred = 0, noncausal = 0, stale = 0, missing = 0;
        for (Py_ssize_t l = 0; l < nl; ++l) {
            RLink *r = &L[l];
            /* NeighbourLink.advance(t0): the newest by sample time of those due */
            while (r->next < r->np && r->pend[r->next].td <= t0 + TIME_EPS) {
                const Smp *s = &r->pend[r->next];
                if (!r->has_cur || s->t > r->cur.t
                    || (s->t == r->cur.t && r->cur.seq < 0 && s->seq >= 0)) {
                    r->cur = *s;
                    r->has_cur = 1;
                    r->cur_idx = r->next;
                }
                r->next++;
            }
            int st = 0;
            if (r->next < r->np)
                deferred = 1;
            if (!r->has_cur) {
                missing = 1;
                st = 1;
            } else {
                if (r->cur.td > soon)
                    noncausal = 1;
                if (r->cur.seq >= 0 && t1 - r->cur.td > old_by)
                    st = 1;
                nb[l].w = r->w;
                memcpy(nb[l].z, r->cur.z, sizeof nb[l].z);
                memcpy(nb[l].zd, r->cur.zd, sizeof nb[l].zd);
                nb[l].td = r->cur.td;
            }
            flags[3 + l] = st;
            stale += st;
        }
        flags[0] = deferred;
        flags[1] = noncausal;
        flags[2] = stale;
        if (missing) {
            why = 2;
            break;
        }
        /* ok, and every float of its sample finite (nu too: the agent publishes those of
         * a period that is not as held, vector by vector) */
        int ok = period(P, nb, nl, x, chart, kk, t0, t1, row)
                 && finite_n(row + O_Z, O_MMIN + 2 - O_Z);
        memcpy(x, row + O_X, sizeof x);
        chart = row[O_CHART] != 0.0;
        kk[0] = row[O_K];
        kk[1] = row[O_K + 1];
        if (!ok) {
            why = 1;
            ++p;
            break;
        }
    }
    double *fin = A + n * (3 + nl);
    for (Py_ssize_t l = 0; l < nl; ++l) {
        fin[2 * l] = (double)L[l].cur_idx;
        fin[2 * l + 1] = (double)L[l].next;
    }
    result = Py_BuildValue("(ni)", p, why);
done:
    PyMem_Free(nb);
    rlinks_free(L, nl);
    buf_release(&bp);
    buf_release(&bx);
    buf_release(&bk);
    buf_release(&bo);
    buf_release(&ba);
    buf_release(&bb);
    buf_release(&br);
    buf_release(&bm);
    return result;
}

PyDoc_STRVAR(integrate_doc,
"integrate(params, x, chart, k, t0, t1, neighbours, out) -> int\n\n"
"The integration alone (no fallback): out = x (5), chart, k (2), nfev, status, t_fail,\n"
"margins_min (2), switches; returns the status (0: reached t1).");

static PyObject *py_integrate(PyObject *self, PyObject *args)
{
    Call a;
    (void)self;
    if (call_parse(args, &a, 14) < 0)
        return NULL;
    Ctx c;
    ctx_init(&c, a.P, a.nb, a.m);
    double x[NX], k[2], q[NX];
    int chart = a.chart;
    memcpy(x, a.X, sizeof x);
    k[0] = a.Kk[0];
    k[1] = a.Kk[1];
    hold_input(&c, a.P, a.t0, x, chart, k);
    Res r = {0};
    chart_q(x, chart, k, q);
    margins_of(q, r.mmin);
    Opts o = {a.P[P_RTOL], a.P[P_ATOL], a.P[P_DELTA], a.P[P_MAX_STEP], 1};
    integrate(&c, a.t0, a.t1, x, &chart, k, &o, &r);
    double *O = a.O;
    memcpy(O, x, sizeof x);
    O[5] = chart;
    O[6] = k[0];
    O[7] = k[1];
    O[8] = (double)c.nfev;
    O[9] = r.status;
    O[10] = r.t_fail;
    O[11] = r.mmin[0];
    O[12] = r.mmin[1];
    O[13] = (double)r.switches;
    call_release(&a);
    return PyLong_FromLong(r.status);
}

PyDoc_STRVAR(evaluate_doc,
"evaluate(params, x, chart, k, t, t_unused, neighbours, out) -> None\n\n"
"The pieces at one state and time, for tests: out = z (5), S (5), u (3), nu (3),\n"
"dx/dt in the state's chart (5), zdot (5), margins (2).");

static PyObject *py_evaluate(PyObject *self, PyObject *args)
{
    Call a;
    (void)self;
    if (call_parse(args, &a, 28) < 0)
        return NULL;
    Ctx c;
    ctx_init(&c, a.P, a.nb, a.m);
    double t = a.t0, *O = a.O, q[NX];
    int chart = a.chart;
    hold_input(&c, a.P, t, a.X, chart, a.Kk);
    chart_z(&c, t, a.X, chart, a.Kk, O);
    neighbour_sum(&c, t, c.hold == HOLD_FOH, O + 5);
    input(&c, t, O, O + 10);
    chart_q(a.X, chart, a.Kk, q);
    {
        Trig g;
        double zq[NX];
        trig(q, &g);
        q_to_z(&c, t, q, &g, zq);
        u_to_nu(&c, q, &g, zq, O + 10, O + 13);
    }
    rhs(&c, t, a.X, chart, O + 16);
    {
        const double *z = O, *u = O + 10;
        double *zd = O + 21;
        clock_at(&c, t);
        double w = c.rho * c.sin_t, wd = c.rho * c.cos_t, g1 = c.g1, g2 = c.g2, u1 = u[0];
        zd[0] = u1 - w;
        zd[1] = -g1 * z[1] * (w * w) + w * z[3] + (u1 - w) * (z[3] - g1 * w * z[1]);
        zd[2] = -g2 * z[2] * (w * w) + w * z[4] + (u1 - w) * (z[4] - g2 * w * z[2]);
        zd[3] = u[1] + g1 * wd * z[1] + g1 * w * u1 * z[3] - (g1 * g1) * (w * w) * u1 * z[1];
        zd[4] = u[2] + g2 * wd * z[2] + g2 * w * u1 * z[4] - (g2 * g2) * (w * w) * u1 * z[2];
    }
    margins_of(q, O + 26);
    call_release(&a);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"step", py_step, METH_VARARGS, step_doc},
    {"round", py_round, METH_VARARGS, round_doc},
    {"integrate", py_integrate, METH_VARARGS, integrate_doc},
    {"evaluate", py_evaluate, METH_VARARGS, evaluate_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "nhfleet.agents._cstep",
    "One robot's control period (law, transform, plant, DOP853 with chart events), "
    "compiled; the Python interface is nhfleet.agents.cstep.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__cstep(void)
{
    PyObject *m = PyModule_Create(&module);
    if (!m)
        return NULL;
    if (PyModule_AddIntConstant(m, "P_COUNT", P_COUNT) < 0
        || PyModule_AddIntConstant(m, "O_COUNT", O_COUNT) < 0
        || PyModule_AddIntConstant(m, "ABI", 3) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
