#include "config.h"
#include "model.h"

/* The Real variables in value-reference order, so that get and set are one table lookup. */
static double *variable(ModelInstance *comp, ValueReference vr) {
    if (vr >= vr_x && vr < vr_x + N_X) return &M(x)[vr - vr_x];
    if (vr >= vr_der_x && vr < vr_der_x + N_X) return &M(der_x)[vr - vr_der_x];
    if (vr == vr_u) return &M(u);
    if (vr == vr_d) return &M(d);
    if (vr >= vr_fs && vr < vr_fs + N_Y) return &M(fs)[vr - vr_fs];
    if (vr >= vr_y && vr < vr_y + N_Y) return &M(y)[vr - vr_y];
    if (vr >= vr_A && vr < vr_A + N_X * N_X) return &M(A)[(vr - vr_A) / N_X][(vr - vr_A) % N_X];
    if (vr >= vr_B && vr < vr_B + N_X) return &M(B)[vr - vr_B];
    if (vr >= vr_Bd && vr < vr_Bd + N_X) return &M(Bd)[vr - vr_Bd];
    if (vr >= vr_C && vr < vr_C + N_Y * N_X) return &M(C)[(vr - vr_C) / N_X][(vr - vr_C) % N_X];
    if (vr >= vr_Dd && vr < vr_Dd + N_Y) return &M(Dd)[vr - vr_Dd];
    if (vr == vr_u_max) return &M(u_max);
    return NULL;
}

Status setStartValues(ModelInstance *comp) {
    ASSERT_NOT_NULL2(comp);
    for (int i = 0; i < N_X; i++) {
        M(x)[i] = 0;
        M(B)[i] = 0;
        M(Bd)[i] = 0;
        for (int j = 0; j < N_X; j++) M(A)[i][j] = i == j ? -1 : 0;
    }
    for (int i = 0; i < N_Y; i++) {
        M(fs)[i] = 0;
        M(Dd)[i] = 0;
        for (int j = 0; j < N_X; j++) M(C)[i][j] = 0;
    }
    M(u) = 0;
    M(d) = 0;
    M(u_max) = 1e300;
    comp->isDirtyValues = true;
    return OK;
}

Status calculateValues(ModelInstance *comp) {
    ASSERT_NOT_NULL2(comp);
    const double u = M(u) > M(u_max) ? M(u_max) : (M(u) < -M(u_max) ? -M(u_max) : M(u));
    for (int i = 0; i < N_X; i++) {
        double s = M(B)[i] * u + M(Bd)[i] * M(d);
        for (int j = 0; j < N_X; j++) s += M(A)[i][j] * M(x)[j];
        M(der_x)[i] = s;
    }
    for (int i = 0; i < N_Y; i++) {
        double s = M(fs)[i] + M(Dd)[i] * M(d);
        for (int j = 0; j < N_X; j++) s += M(C)[i][j] * M(x)[j];
        M(y)[i] = s;
    }
    comp->isDirtyValues = false;
    return OK;
}

Status getFloat64(ModelInstance *comp, ValueReference vr, double values[], size_t nValues, size_t *index) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(values);
    ASSERT_NOT_NULL2(index);
    calculateValues(comp);
    ASSERT_NVALUES(1);
    if (vr == vr_time) {
        values[(*index)++] = comp->time;
        return OK;
    }
    double *p = variable(comp, vr);
    if (!p) {
        logError(comp, "Get Float64 is not allowed for value reference %u.", vr);
        return Error;
    }
    values[(*index)++] = *p;
    return OK;
}

Status setFloat64(ModelInstance *comp, ValueReference vr, const double values[], size_t nValues, size_t *index) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(values);
    ASSERT_NOT_NULL2(index);
    ASSERT_NVALUES(1);
    double *p = variable(comp, vr);
    if (!p || (vr >= vr_der_x && vr < vr_der_x + N_X) || (vr >= vr_y && vr < vr_y + N_Y)) {
        logError(comp, "Set Float64 is not allowed for value reference %u.", vr);
        return Error;
    }
    *p = values[(*index)++];
    comp->isDirtyValues = true;
    return OK;
}

size_t getNumberOfContinuousStates(ModelInstance *comp) {
    UNUSED(comp);
    return N_X;
}

Status getContinuousStates(ModelInstance *comp, double x[], size_t nx) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(x);
    ASSERT_SIZE_T(nx, N_X);
    for (int i = 0; i < N_X; i++) x[i] = M(x)[i];
    return OK;
}

Status getNominalsOfContinuousStates(ModelInstance *comp, double nominals[], size_t nx) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(nominals);
    ASSERT_SIZE_T(nx, N_X);
    for (int i = 0; i < N_X; i++) nominals[i] = 1.0;
    return OK;
}

Status setContinuousStates(ModelInstance *comp, const double x[], size_t nx) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(x);
    ASSERT_SIZE_T(nx, N_X);
    for (int i = 0; i < N_X; i++) M(x)[i] = x[i];
    comp->isDirtyValues = true;
    return OK;
}

Status getDerivatives(ModelInstance *comp, double dx[], size_t nx) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(dx);
    ASSERT_SIZE_T(nx, N_X);
    calculateValues(comp);
    for (int i = 0; i < N_X; i++) dx[i] = M(der_x)[i];
    return OK;
}

/* Exact partial derivatives (the sensitivity of the saturation is 1 inside the limits, 0 outside). */
Status getPartialDerivative(ModelInstance *comp, ValueReference unknown, ValueReference known, double *partialDerivative) {
    ASSERT_NOT_NULL2(comp);
    ASSERT_NOT_NULL2(partialDerivative);
    const double slope = (M(u) > M(u_max) || M(u) < -M(u_max)) ? 0.0 : 1.0;
    double p = 0;
    if (unknown >= vr_der_x && unknown < vr_der_x + N_X) {
        const int i = (int)(unknown - vr_der_x);
        if (known >= vr_x && known < vr_x + N_X) p = M(A)[i][known - vr_x];
        else if (known == vr_u) p = M(B)[i] * slope;
        else if (known == vr_d) p = M(Bd)[i];
    } else if (unknown >= vr_y && unknown < vr_y + N_Y) {
        const int i = (int)(unknown - vr_y);
        if (known >= vr_x && known < vr_x + N_X) p = M(C)[i][known - vr_x];
        else if (known == vr_d) p = M(Dd)[i];
        else if (known >= vr_fs && known < vr_fs + N_Y) p = (known - vr_fs) == (ValueReference)i ? 1.0 : 0.0;
    }
    *partialDerivative = p;
    return OK;
}

Status eventUpdate(ModelInstance *comp) {
    ASSERT_NOT_NULL2(comp);
    comp->valuesOfContinuousStatesChanged   = false;
    comp->nominalsOfContinuousStatesChanged = false;
    comp->terminateSimulation               = false;
    comp->nextEventTimeDefined              = false;
    return OK;
}
