/* Plant of one agent (as fmus/masfdi_plant.py): x+ = Phi x + Gamma [u; f; d],
 * y = C x + Df f + Dd d, with Phi, Gamma the exact ZOH for the step STEP (computed at build
 * time by masfdi.runtime.zoh and baked into model.h, so this FMU refuses any other step).
 * With internal_noise, d is sample k // (t_c / h) of numpy's
 * Generator(PCG64(SeedSequence([noise_seed, agent]))).standard_normal(ND), scaled by
 * sqrt(power / t_c): the same numbers as the pythonfmu plant, bit for bit. */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "masfdi_fmu.h"
#include "masfdi_rng.h"

struct Model {
    masfdi_pcg64 rng;
    double scale, noise[ND > 0 ? ND : 1], d[ND > 0 ? ND : 1];
    long noise_index, noise_steps, k;
    int noise_on, have_h;
};

static void draw_to(Model *m, long n) {
    int i;
    while (m->noise_index < n) {
        for (i = 0; i < ND; i++) m->noise[i] = m->scale * masfdi_standard_normal(&m->rng);
        m->noise_index += 1;
    }
}

static const double *disturbance(Instance *inst, long k) {
    Model *m = inst->model;
    int i;
    if (!m->noise_on) {
        for (i = 0; i < ND; i++) m->d[i] = inst->v[VR_d[i]];
        return m->d;
    }
    draw_to(m, m->noise_steps ? k / m->noise_steps : 0);
    return m->noise;
}

static void output(Instance *inst, const double *d) {
    double *v = inst->v;
    int i, j;
    for (i = 0; i < NY; i++) {
        double cx = 0.0, df = 0.0, dd = 0.0;
        for (j = 0; j < NX; j++) cx += PLANT_C[i][j] * v[VR_x[j]];
        for (j = 0; j < NF; j++) df += PLANT_DF[i][j] * v[VR_f[j]];
        for (j = 0; j < ND; j++) dd += PLANT_DD[i][j] * d[j];
        v[VR_y[i]] = (cx + df) + dd;
    }
}

/* The plant's _initialise: state x0, a fresh noise stream, y at the start. Returns an error
 * message, or NULL. */
static const char *initialise(Instance *inst, char *msg, int size) {
    Model *m = inst->model;
    double *v = inst->v, power = v[VR_noise_power[0]], tc = v[VR_noise_correlation_time[0]];
    char b[32];
    int i;
    for (i = 0; i < NX; i++)
        if (!isfinite(v[VR_x0[i]])) return "initial state x0 is NaN or infinite";
    m->noise_on = v[VR_internal_noise[0]] != 0.0;
    if (m->noise_on) {
        uint32_t words[4];
        int n;
        double seed = v[VR_noise_seed[0]];
        if (!(isfinite(power) && power >= 0))
            return snprintf(msg, size, "noise_power must be finite and >= 0, got %s", masfdi_repr(power, b, sizeof b)), msg;
        if (!(isfinite(tc) && tc > 0))
            return snprintf(msg, size, "noise_correlation_time must be finite and > 0, got %s",
                            masfdi_repr(tc, b, sizeof b)), msg;
        if (seed < 0) return snprintf(msg, size, "noise_seed must be >= 0, got %.0f", seed), msg;
        n = masfdi_int_words((uint64_t)seed, words);
        n += masfdi_int_words((uint64_t)AGENT, words + n);
        masfdi_pcg64_seed(&m->rng, words, n);
        m->scale = sqrt(power / tc);
        m->noise_index = -1;
        memset(m->noise, 0, sizeof m->noise);
    }
    m->have_h = 0;
    m->k = 0;
    m->noise_steps = 0;
    for (i = 0; i < NX; i++) v[VR_x[i]] = v[VR_x0[i]];
    output(inst, disturbance(inst, 0));
    return NULL;
}

static const char *bad_input(Instance *inst, char *msg, int size) {
    static const char *names[] = {"u", "f", "d"};
    const unsigned *vrs[] = {VR_u, VR_f, VR_d};
    int sizes[] = {NU, NF, ND}, g, i;
    char b[32];
    for (g = 0; g < (inst->model->noise_on ? 2 : 3); g++)
        for (i = 0; i < sizes[g]; i++)
            if (!isfinite(inst->v[vrs[g][i]]))
                return snprintf(msg, size, "input %s[%d] is %s (NaN or infinite)", names[g], i + 1,
                                masfdi_repr(inst->v[vrs[g][i]], b, sizeof b)), msg;
    return NULL;
}

int model_create(Instance *inst) {
    char msg[256];
    inst->model = masfdi_calloc(inst, 1, sizeof(Model));
    if (!inst->model) return 0;
    initialise(inst, msg, sizeof msg); /* inconsistent defaults are reported at exitInitializationMode */
    return 1;
}

void model_destroy(Instance *inst) {
    masfdi_free(inst, inst->model);
    inst->model = NULL;
}

fmi2Status model_exit_initialization(Instance *inst) {
    char msg[256], b[32];
    const char *problem;
    if (!isfinite(inst->t0)) return masfdi_fail(inst, "start time must be finite, got %s", masfdi_repr(inst->t0, b, sizeof b));
    inst->model->noise_on = inst->v[VR_internal_noise[0]] != 0.0;
    if ((problem = bad_input(inst, msg, sizeof msg)) != NULL) return masfdi_fail(inst, "%s", problem);
    if ((problem = initialise(inst, msg, sizeof msg)) != NULL) return masfdi_fail(inst, "%s", problem);
    return fmi2OK;
}

fmi2Status model_do_step(Instance *inst, double t, double h) {
    Model *m = inst->model;
    double *v = inst->v, w[NU + NF + ND > 0 ? NU + NF + ND : 1], x[NX];
    const double *d;
    const char *problem;
    char msg[256], b1[32], b2[32];
    int i, j;
    if (!m->have_h) {
        if (fabs(h - STEP) > 1e-9 * STEP)
            return masfdi_fail(inst, "this native FMU was built for the communication step %s s (its ZOH matrices "
                               "are baked in), got %s", masfdi_repr(STEP, b1, sizeof b1), masfdi_repr(h, b2, sizeof b2));
        if (m->noise_on) {
            m->noise_steps = masfdi_steps_per(v[VR_noise_correlation_time[0]], h);
            if (!m->noise_steps)
                return masfdi_fail(inst, "noise_correlation_time (%g s) is not a whole multiple of the step size (%g s)",
                                   v[VR_noise_correlation_time[0]], h);
        }
        m->have_h = 1;
    }
    if (fabs(h - STEP) > 1e-9 * STEP)
        return masfdi_fail(inst, "step size changed from %s to %s; this FMU needs a constant communication step",
                           masfdi_repr(STEP, b1, sizeof b1), masfdi_repr(h, b2, sizeof b2));
    {
        double expected = inst->t0 + m->k * STEP;
        if (!(fabs(t - expected) <= 1e-6 * STEP + 1e-12 * (fabs(expected) > 1.0 ? fabs(expected) : 1.0)))
            return masfdi_fail(inst, "doStep at t = %s, expected t = %s (step %ld)", masfdi_repr(t, b1, sizeof b1),
                               masfdi_repr(expected, b2, sizeof b2), m->k);
    }
    if ((problem = bad_input(inst, msg, sizeof msg)) != NULL) return masfdi_fail(inst, "%s", problem);
    d = disturbance(inst, m->k);
    for (i = 0; i < NU; i++) w[i] = v[VR_u[i]];
    for (i = 0; i < NF; i++) w[NU + i] = v[VR_f[i]];
    for (i = 0; i < ND; i++) w[NU + NF + i] = d[i];
    for (i = 0; i < NX; i++) {
        double px = 0.0, gw = 0.0;
        for (j = 0; j < NX; j++) px += PLANT_PHI[i][j] * v[VR_x[j]];
        for (j = 0; j < NU + NF + ND; j++) gw += PLANT_GAMMA[i][j] * w[j];
        x[i] = px + gw;
    }
    for (i = 0; i < NX; i++) v[VR_x[i]] = x[i];
    output(inst, d);
    m->k += 1;
    return fmi2OK;
}
