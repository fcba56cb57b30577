/* Stimulus of one agent (as fmus/masfdi_stimulus.py): u = u_amplitude from t = 0 (u_step_amplitude
 * from u_step_time on, where u_step_time > 0: masfdi.runtime.operating_input), f = the sum
 * of the amplitudes of the fault episodes active at t (from the first step at or after start to
 * the first at or after stop, excluded; masfdi_first_step).
 * For a plant FMU of the user's (STIMULUS_NOISE), also the disturbance d: sample
 * floor((t - t0) / t_c) of numpy's Generator(PCG64(SeedSequence([noise_seed, agent]))).standard_normal(ND),
 * scaled by sqrt(power / t_c), the masfdi plant's noise bit for bit; and plant_input[m], the sum of
 * the u, f and d outputs mapped to the plant's input m (PLANT_INPUT_VR from PLANT_INPUT_FIRST[m] on).
 * With STIMULUS_U_INPUT (the plant FMU's u comes from the user's controller), u is not a step but the
 * inputs u_in held over the last step (0 before the first step), as the pythonfmu stimulus.
 * Outputs after doStep(t, h) are the values at t + h; time is base + k h from a step counter
 * while the step size stays the same (any step size is accepted). */
#include <math.h>
#include <stdio.h>
#include <string.h>
#include "masfdi_fmu.h"
#if STIMULUS_NOISE
#include "masfdi_rng.h"
#endif

#define TIME_EPS 1e-9

struct Model {
    double base, h;
    int have_h;
    long k;
    double u_held[NU > 0 ? NU : 1];
#if STIMULUS_NOISE
    masfdi_pcg64 rng;
    double scale, tc, noise[ND];
    long noise_index;
    int noise_ready;  /* from exitInitializationMode on: before it, d keeps its start value */
#endif
};

#if STIMULUS_NOISE
static void disturbance(Instance *inst, double t) {
    Model *m = inst->model;
    long n = (long)floor((t - inst->t0) / m->tc + TIME_EPS), i;
    if (n < 0) n = 0;
    while (m->noise_index < n) {
        for (i = 0; i < ND; i++) m->noise[i] = m->scale * masfdi_standard_normal(&m->rng);
        m->noise_index += 1;
    }
    for (i = 0; i < ND; i++) inst->v[VR_d[i]] = m->noise[i];
}

/* A fresh noise stream from the parameters; an error message, or NULL. */
static const char *start_noise(Instance *inst, char *msg, int size) {
    Model *m = inst->model;
    double *v = inst->v, power = v[VR_noise_power[0]], tc = v[VR_noise_correlation_time[0]];
    double seed = v[VR_noise_seed[0]];
    uint32_t words[4];
    char b[32];
    int n;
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
    m->tc = tc;
    m->noise_index = -1;
    memset(m->noise, 0, sizeof m->noise);
    m->noise_ready = 1;
    return NULL;
}
#endif


/* The outputs at t = base + k h: an edge at t0 is passed from step masfdi_first_step(t0 - base, h) on
 * (before the first step, whose size is not known yet, with h = 1 s), as the pythonfmu stimulus. */
static void evaluate(Instance *inst) {
    Model *m = inst->model;
    double *v = inst->v, f[NF > 0 ? NF : 1], h = m->have_h ? m->h : 1.0;
    long step = m->have_h ? m->k : 0;
    int k, e;
#if STIMULUS_U_INPUT
    for (k = 0; k < NU; k++) v[VR_u[k]] = m->u_held[k];
#else
    int on = step >= masfdi_first_step(-m->base, h),
        stepped = v[VR_u_step_time[0]] > 0 && step >= masfdi_first_step(v[VR_u_step_time[0]] - m->base, h);
    for (k = 0; k < NU; k++) v[VR_u[k]] = on ? (stepped ? v[VR_u_step_amplitude[k]] : v[VR_u_amplitude[k]]) : 0.0;
#endif
    for (k = 0; k < NF; k++) f[k] = 0.0;
    for (e = 0; e < NE; e++) {
        if (masfdi_first_step(v[VR_fault_start[e]] - m->base, h) <= step &&
            step < masfdi_first_step(v[VR_fault_stop[e]] - m->base, h))
            for (k = 0; k < NF; k++) f[k] += v[VR_fault_amplitude[e * NF + k]];
    }
    for (k = 0; k < NF; k++) v[VR_f[k]] = f[k];
#if STIMULUS_NOISE
    if (m->noise_ready) disturbance(inst, m->have_h ? m->base + m->k * m->h : m->base);
#endif
    for (k = 0; k < NPLANT_INPUTS; k++) {
        double sum = 0.0;
        for (e = PLANT_INPUT_FIRST[k]; e < PLANT_INPUT_FIRST[k + 1]; e++) sum += v[PLANT_INPUT_VR[e]];
        v[VR_plant_input[k]] = sum;
    }
}

int model_create(Instance *inst) {
    inst->model = masfdi_calloc(inst, 1, sizeof(Model));
    if (!inst->model) return 0;
    evaluate(inst);
    return 1;
}

void model_destroy(Instance *inst) {
    masfdi_free(inst, inst->model);
    inst->model = NULL;
}

fmi2Status model_exit_initialization(Instance *inst) {
    Model *m = inst->model;
    int k, e;
#if !STIMULUS_U_INPUT
    for (k = 0; k < NU; k++)
        if (!isfinite(inst->v[VR_u_amplitude[k]]) || !isfinite(inst->v[VR_u_step_amplitude[k]])) goto bad;
    if (!isfinite(inst->v[VR_u_step_time[0]])) goto bad;
#endif
    for (e = 0; e < NE; e++) {
        if (!isfinite(inst->v[VR_fault_start[e]]) || !isfinite(inst->v[VR_fault_stop[e]])) goto bad;
        for (k = 0; k < NF; k++)
            if (!isfinite(inst->v[VR_fault_amplitude[e * NF + k]])) goto bad;
    }
    if (!isfinite(inst->t0)) goto bad;
#if STIMULUS_NOISE
    {
        char msg[160];
        const char *problem = start_noise(inst, msg, sizeof msg);
        if (problem) return masfdi_fail(inst, "%s", problem);
    }
#endif
    m->base = inst->t0;
    m->have_h = 0;
    m->k = 0;
    for (k = 0; k < NU; k++) m->u_held[k] = 0.0;
    evaluate(inst);
    return fmi2OK;
bad:
    return masfdi_fail(inst, "a parameter or the start time is NaN or infinite");
}

fmi2Status model_do_step(Instance *inst, double t, double h) {
    Model *m = inst->model;
    double expected = m->have_h ? m->base + m->k * m->h : m->base;
    char b1[32], b2[32];
    if (!isfinite(t)) return masfdi_fail(inst, "current time must be finite, got %s", masfdi_repr(t, b1, sizeof b1));
    if (fabs(t - expected) > 1e-6 * h + 1e-12 * (fabs(expected) > 1.0 ? fabs(expected) : 1.0))
        return masfdi_fail(inst, "doStep at t = %s, but the previous step ended at %s", masfdi_repr(t, b1, sizeof b1),
                           masfdi_repr(expected, b2, sizeof b2));
    if (!m->have_h || fabs(h - m->h) > TIME_EPS * m->h) {
        /* a new (or the first) step size: a new time base t = base + k h */
        m->base = expected;
        m->h = h;
        m->have_h = 1;
        m->k = 0;
    }
#if STIMULUS_U_INPUT
    {
        int k;
        for (k = 0; k < NU; k++)
            if (!isfinite(inst->v[VR_u_in[k]])) return masfdi_fail(inst, "an input u_in is NaN or infinite");
        for (k = 0; k < NU; k++) m->u_held[k] = inst->v[VR_u_in[k]];
    }
#endif
    m->k += 1;
    evaluate(inst);
    return fmi2OK;
}
