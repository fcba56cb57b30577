/* Observer, residual evaluator and isolation decision of one agent i (as
 * fmus/masfdi_observer.py). In doStep(t_k, h) with the inputs held at t_k:
 * z = (y_i - y_j) stacked over the neighbours; r = z - C xhat; J = windowed RMS of r over
 * W = round(window / h) samples; flag = J > J_th (0 before t_skip); decision = Algorithm 1
 * from the own flags and the neighbours' flags{j} (decision_rule 0: the nearest single-fault hypothesis
 * within max_mismatched_blocks blocks, 0 blocks being the paper's exact rule; 1: the hypothesis that
 * explains the fired blocks best, ties to the own blocks' log(J/J_th)), held until a new one has persisted
 * confirm_time; xhat+ = Phi xhat + Gamma [u; z], the exact ZOH of
 * xhat' = (A - L C) xhat + B_u u + L z for the step STEP (baked into model.h).
 * Where offset_gain is not all zero, r -= K [x_m; u; 1] with x_m+ = OFF_PHI x_m + OFF_GAMMA u from 0; where
 * threshold_slope > 0, the flag is J > J_th + slope * (windowed RMS of |u|): masfdi.runtime.Absorber. */
#include <math.h>
#include <string.h>
#include "masfdi_fmu.h"

#define NOFF (NX + NUALL + 1) /* columns of the offset model's K */

struct Model {
    double *squares; /* W x NZ ring of r^2 */
    double *u_squares; /* W ring of |u|^2 (the adaptive threshold) */
    double xm[NX];   /* the offset model's state */
    long window_samples, next, confirm_steps, count, k;
    int have_h, value, candidate, offsets, adaptive;
};

static int fired(const double *flags, int block) {
    double mx = flags[block * NY];
    int c;
    for (c = 1; c < NY; c++)
        if (flags[block * NY + c] > mx) mx = flags[block * NY + c];
    return mx > 0.5;
}

/* masfdi.runtime.decide: the single-fault hypothesis whose predictions differ from the patterns this
 * agent sees (its own blocks and each neighbour's) in the fewest blocks, if no other is as near and
 * it differs in at most `budget` blocks (0: it predicts every pattern exactly); else 0. */
static int decide(const double *own_flags, const double *nb_flags, long budget) {
    int own_fired[NMEMBERS], nb_fired[NFLAGS / NY > 0 ? NFLAGS / NY : 1];
    int any = 0, b, p, q, result = 0, best = -1, ties = 0;
    for (b = 0; b < NMEMBERS - 1; b++) any |= own_fired[b] = fired(own_flags, b);
    for (b = 0; b < NFLAGS / NY; b++) any |= nb_fired[b] = fired(nb_flags, b);
    if (!any) return 0;
    for (q = 0; q < NCANDIDATES; q++) {
        int k = CANDIDATES[q], wrong = 0;
        /* pattern of the agent itself: members MEMBERS */
        for (b = 0; b < NMEMBERS - 1; b++)
            wrong += ((k == MEMBERS[0] || k == MEMBERS[b + 1]) != own_fired[b]);
        /* pattern of each neighbour p: its members NB_MEMBERS[p], blocks from NB_BLOCK0[p] */
        for (p = 0; p < NMEMBERS - 1; p++)
            for (b = 0; b < NB_NMEMBERS[p] - 1; b++)
                wrong += ((k == NB_MEMBERS[p][0] || k == NB_MEMBERS[p][b + 1]) != nb_fired[NB_BLOCK0[p] + b]);
        if (best < 0 || wrong < best) {
            best = wrong;
            result = k;
            ties = 0;
        } else if (wrong == best) {
            ties += 1;
        }
    }
    return best <= budget && !ties ? result : 0;
}

#define MARGIN_LIMIT 1e12
#define LIT_COST 2

/* masfdi.runtime.block_margins of the own pattern, the same operations in the same order */
static void block_margins(const double *J, double J_th, double *margin) {
    int b, c;
    for (b = 0; b < NMEMBERS - 1; b++) {
        double peak = J[b * NY], ratio;
        for (c = 1; c < NY; c++)
            if (J[b * NY + c] > peak) peak = J[b * NY + c];
        ratio = J_th > 0 ? peak / J_th : (peak > 0 ? MARGIN_LIMIT : 1.0);
        if (ratio < 1.0 / MARGIN_LIMIT) ratio = 1.0 / MARGIN_LIMIT;
        if (ratio > MARGIN_LIMIT) ratio = MARGIN_LIMIT;
        margin[b] = log(ratio);
    }
}

/* masfdi.runtime.explain: the cheapest hypothesis (LIT_COST per fired block it does not predict, 1 per
 * predicted block that stayed silent) among those that predict a fired block; equally cheap ones are
 * told apart by the evidence, the own margins summed with + where the hypothesis predicts the block and
 * - where not; a tie in evidence too (or nothing fired) names nobody. */
static int explain(const double *own_flags, const double *nb_flags, const double *margin) {
    int own_fired[NMEMBERS], nb_fired[NFLAGS / NY > 0 ? NFLAGS / NY : 1];
    int any = 0, b, p, q, named = 0, tied = 0;
    long best = -1;
    double evidence = 0.0;
    for (b = 0; b < NMEMBERS - 1; b++) any |= own_fired[b] = fired(own_flags, b);
    for (b = 0; b < NFLAGS / NY; b++) any |= nb_fired[b] = fired(nb_flags, b);
    if (!any) return 0;
    for (q = 0; q < NCANDIDATES; q++) {
        int k = CANDIDATES[q];
        long lit = 0, missing = 0, explained = 0, cost;
        double e = 0.0;
        for (b = 0; b < NMEMBERS - 1; b++) {
            int predicted = k == MEMBERS[0] || k == MEMBERS[b + 1];
            lit += own_fired[b] && !predicted;
            missing += predicted && !own_fired[b];
            explained += own_fired[b] && predicted;
        }
        for (p = 0; p < NMEMBERS - 1; p++)
            for (b = 0; b < NB_NMEMBERS[p] - 1; b++) {
                int predicted = k == NB_MEMBERS[p][0] || k == NB_MEMBERS[p][b + 1], on = nb_fired[NB_BLOCK0[p] + b];
                lit += on && !predicted;
                missing += predicted && !on;
                explained += on && predicted;
            }
        if (!explained) continue;
        cost = LIT_COST * lit + missing;
        if (best >= 0 && cost > best) continue;
        for (b = 0; b < NMEMBERS - 1; b++)
            e += (k == MEMBERS[0] || k == MEMBERS[b + 1]) ? margin[b] : -margin[b];
        if (best < 0 || cost < best || e > evidence) {
            best = cost;
            named = k;
            evidence = e;
            tied = 0;
        } else if (e == evidence) {
            tied = 1;
        }
    }
    return tied ? 0 : named;
}

/* masfdi.runtime.Confirmation.update */
static int confirm(Model *m, int candidate) {
    if (candidate == m->value) {
        m->count = 0;
        return m->value;
    }
    if (candidate != m->candidate) {
        m->candidate = candidate;
        m->count = 0;
    }
    m->count += 1;
    if (m->count >= m->confirm_steps) {
        m->value = candidate;
        m->count = 0;
    }
    return m->value;
}

int model_create(Instance *inst) {
    int k;
    inst->model = masfdi_calloc(inst, 1, sizeof(Model));
    if (!inst->model) return 0;
    for (k = 0; k < NX; k++) inst->v[VR_xhat[k]] = inst->v[VR_xhat0[k]];
    return 1;
}

void model_destroy(Instance *inst) {
    if (!inst->model) return;
    masfdi_free(inst, inst->model->squares);
    masfdi_free(inst, inst->model->u_squares);
    masfdi_free(inst, inst->model);
    inst->model = NULL;
}

fmi2Status model_exit_initialization(Instance *inst) {
    Model *m = inst->model;
    double *v = inst->v;
    char b[32];
    int k, ok = isfinite(v[VR_window[0]]) && isfinite(v[VR_t_skip[0]]) && isfinite(v[VR_confirm_time[0]]) &&
                isfinite(inst->t0);
    for (k = 0; k < NX; k++) ok = ok && isfinite(v[VR_xhat0[k]]);
    for (k = 0; k < NZ * NOFF; k++) ok = ok && isfinite(v[VR_offset_gain[k]]);
    ok = ok && isfinite(v[VR_threshold_slope[0]]);
    if (!ok)
        return masfdi_fail(inst, "a parameter (window, t_skip, confirm_time, threshold_slope, xhat0, offset_gain) or "
                           "the start time is NaN or infinite");
    if (v[VR_threshold_slope[0]] < 0)
        return masfdi_fail(inst, "threshold_slope = %s refused: below its minimum 0",
                           masfdi_repr(v[VR_threshold_slope[0]], b, sizeof b));
    if (!(v[VR_window[0]] > 0))
        return masfdi_fail(inst, "window must be > 0, got %s", masfdi_repr(v[VR_window[0]], b, sizeof b));
    if (v[VR_t_skip[0]] < 0)
        return masfdi_fail(inst, "t_skip = %s refused: below its minimum 0", masfdi_repr(v[VR_t_skip[0]], b, sizeof b));
    if (v[VR_max_mismatched_blocks[0]] < 0)
        return masfdi_fail(inst, "max_mismatched_blocks must be >= 0, got %.0f", v[VR_max_mismatched_blocks[0]]);
    if (v[VR_decision_rule[0]] < 0 || v[VR_decision_rule[0]] > 1)
        return masfdi_fail(inst, "decision_rule must be one of 0..1, got %.0f", v[VR_decision_rule[0]]);
    for (k = 0; k < NX; k++) v[VR_xhat[k]] = v[VR_xhat0[k]];
    for (k = 0; k < NZ; k++) v[VR_r[k]] = v[VR_J[k]] = v[VR_flag[k]] = 0.0;
    v[VR_decision[0]] = 0.0;
    m->have_h = 0;
    m->k = 0;
    return fmi2OK;
}

fmi2Status model_do_step(Instance *inst, double t, double h) {
    Model *m = inst->model;
    double *v = inst->v, z[NZ], r[NZ], J[NZ], flag[NZ], w[NUALL + NZ], xh[NX], nb[NFLAGS > 0 ? NFLAGS : 1];
    double J_th = v[VR_J_th[0]], tk;
    char b1[32], b2[32];
    int i, j, any = 0, candidate;
    if (!m->have_h) {
        long samples = (long)nearbyint(v[VR_window[0]] / h);
        if (fabs(h - STEP) > 1e-9 * STEP)
            return masfdi_fail(inst, "this native FMU was built for the communication step %s s (its ZOH matrices "
                               "are baked in), got %s", masfdi_repr(STEP, b1, sizeof b1), masfdi_repr(h, b2, sizeof b2));
        if (samples < 1)
            return masfdi_fail(inst, "window (%g s) is shorter than one step (%g s)", v[VR_window[0]], h);
        m->confirm_steps = masfdi_steps_per(v[VR_confirm_time[0]], h);
        if (!m->confirm_steps)
            return masfdi_fail(inst, "confirm_time (%g s) is not a whole multiple of the step size (%g s)",
                               v[VR_confirm_time[0]], h);
        masfdi_free(inst, m->squares);
        m->squares = masfdi_calloc(inst, (size_t)samples * NZ, sizeof(double));
        if (!m->squares) return masfdi_fail(inst, "out of memory for a window of %ld samples", samples);
        m->window_samples = samples;
        m->next = 0;
        m->offsets = 0;
        for (i = 0; i < NZ * NOFF; i++) m->offsets |= v[VR_offset_gain[i]] != 0.0;
        m->adaptive = v[VR_threshold_slope[0]] > 0;
        for (i = 0; i < NX; i++) m->xm[i] = 0.0;
        masfdi_free(inst, m->u_squares);
        m->u_squares = masfdi_calloc(inst, (size_t)samples, sizeof(double));
        if (!m->u_squares) return masfdi_fail(inst, "out of memory for a window of %ld samples", samples);
        m->value = m->candidate = 0;
        m->count = 0;
        m->have_h = 1;
    }
    if (fabs(h - STEP) > 1e-9 * STEP)
        return masfdi_fail(inst, "step size changed from %s to %s; this FMU needs a constant communication step",
                           masfdi_repr(STEP, b1, sizeof b1), masfdi_repr(h, b2, sizeof b2));
    tk = inst->t0 + m->k * STEP;
    if (!(fabs(t - tk) <= 1e-6 * STEP + 1e-12 * (fabs(tk) > 1.0 ? fabs(tk) : 1.0)))
        return masfdi_fail(inst, "doStep at t = %s, expected t = %s (step %ld)", masfdi_repr(t, b1, sizeof b1),
                           masfdi_repr(tk, b2, sizeof b2), m->k);
    for (i = 0; i < NINPUTS; i++)
        if (!isfinite(v[VR_INPUTS[i]]))
            return masfdi_fail(inst, "input %s is %s (NaN or infinite)", VAR_NAME[VR_INPUTS[i]],
                               masfdi_repr(v[VR_INPUTS[i]], b1, sizeof b1));
    if (!isfinite(J_th)) return masfdi_fail(inst, "J_th must be finite, got %s", masfdi_repr(J_th, b1, sizeof b1));
    if (J_th < 0) return masfdi_fail(inst, "J_th = %s refused: below its minimum 0", masfdi_repr(J_th, b1, sizeof b1));

    for (i = 0; i < NZ; i++) z[i] = v[VR_Y_OWN[i % NY]] - v[VR_Y_NB[i]];
    for (i = 0; i < NZ; i++) {
        double cx = 0.0;
        for (j = 0; j < NX; j++) cx += OBS_C[i][j] * v[VR_xhat[j]];
        r[i] = z[i] - cx;
    }
    for (i = 0; i < NUALL; i++) w[i] = v[VR_U_ALL[i]];
    if (m->offsets) {
        double xn[NX];
        for (i = 0; i < NZ; i++) {
            double s = 0.0;
            for (j = 0; j < NX; j++) s += v[VR_offset_gain[i * NOFF + j]] * m->xm[j];
            for (j = 0; j < NUALL; j++) s += v[VR_offset_gain[i * NOFF + NX + j]] * w[j];
            s += v[VR_offset_gain[i * NOFF + NX + NUALL]];
            r[i] = r[i] - s;
        }
        for (i = 0; i < NX; i++) {
            double px = 0.0, gu = 0.0;
            for (j = 0; j < NX; j++) px += OFF_PHI[i][j] * m->xm[j];
            for (j = 0; j < NUALL; j++) gu += OFF_GAMMA[i][j] * w[j];
            xn[i] = px + gu;
        }
        for (i = 0; i < NX; i++) m->xm[i] = xn[i];
    }
    if (m->adaptive) {
        double n2 = 0.0, s = 0.0, norm;
        long q;
        for (j = 0; j < NUALL; j++) n2 += w[j] * w[j];
        norm = sqrt(n2);
        m->u_squares[m->next] = norm * norm;
        for (q = 0; q < m->window_samples; q++) s += m->u_squares[q];
        J_th = J_th + v[VR_threshold_slope[0]] * sqrt(s / (double)m->window_samples);
    }
    for (i = 0; i < NZ; i++) m->squares[m->next * NZ + i] = r[i] * r[i];
    m->next = (m->next + 1) % m->window_samples;
    for (i = 0; i < NZ; i++) {
        double s = 0.0;
        long q;
        for (q = 0; q < m->window_samples; q++) s += m->squares[q * NZ + i];
        J[i] = sqrt(s / (double)m->window_samples);
    }
    {
        int armed = m->k >= masfdi_first_step(v[VR_t_skip[0]] - inst->t0, STEP);
        for (i = 0; i < NZ; i++) {
            flag[i] = armed && J[i] > J_th ? 1.0 : 0.0;
            any |= flag[i] > 0.5;
        }
    }
    for (i = 0; i < NFLAGS; i++) {
        nb[i] = v[VR_FLAGS[i]];
        any |= nb[i] > 0.5;
    }
    if (!any) {
        candidate = 0;
    } else if (v[VR_decision_rule[0]] == 1) {
        double margin[NMEMBERS];
        block_margins(J, J_th, margin);
        candidate = explain(flag, nb, margin);
    } else {
        candidate = decide(flag, nb, (long)v[VR_max_mismatched_blocks[0]]);
    }
    v[VR_decision[0]] = (double)confirm(m, candidate);
    for (i = 0; i < NZ; i++) w[NUALL + i] = z[i];
    for (i = 0; i < NX; i++) {
        double px = 0.0, gw = 0.0;
        for (j = 0; j < NX; j++) px += OBS_PHI[i][j] * v[VR_xhat[j]];
        for (j = 0; j < NUALL + NZ; j++) gw += OBS_GAMMA[i][j] * w[j];
        xh[i] = px + gw;
    }
    for (i = 0; i < NX; i++) v[VR_xhat[i]] = xh[i];
    for (i = 0; i < NZ; i++) {
        v[VR_r[i]] = r[i];
        v[VR_J[i]] = J[i];
        v[VR_flag[i]] = flag[i];
    }
    m->k += 1;
    return fmi2OK;
}
