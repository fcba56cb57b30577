/* The FMI 2.0 Co-Simulation interface of a native masfdi FMU: instance life cycle, call
 * order, get/set by value reference with the causality rules. The model (stimulus, plant or
 * observer) is in masfdi_<role>.c, the helpers both FMI layers share in masfdi_instance.c. Every refusal is fmi2Error with the
 * reason on the logger; the instance then stays failed until fmi2Reset. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "masfdi_fmu.h"

/* The logger of an FMI 2.0 host: every error, whatever loggingOn says. */
static void log_error(Instance *inst, const char *line) {
    if (inst->cb.logger)
        inst->cb.logger(inst->cb.componentEnvironment, inst->name, fmi2Error, "logStatusError", line);
}

/* ------------------------------------------------------------------ life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String categories[]) {
    (void)c; (void)loggingOn; (void)n; (void)categories;
    return fmi2OK; /* errors are always logged; there is nothing else to log */
}

static void start_values(Instance *inst) {
    memcpy(inst->v, VAR_START, sizeof inst->v);
    inst->phase = PHASE_INSTANTIATED;
    inst->failed = 0;
    inst->reason[0] = 0;
    inst->t0 = 0.0;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance tmp, *inst;
    (void)fmuResourceLocation; (void)visible; (void)loggingOn;
    memset(&tmp, 0, sizeof tmp);
    if (functions) tmp.cb = *functions;
    tmp.log_error = log_error;
    tmp.name = (char *)(instanceName ? instanceName : "?");
    if (fmuType != fmi2CoSimulation) {
        masfdi_fail(&tmp, "this FMU supports Co-Simulation only");
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, MODEL_GUID) != 0) {
        masfdi_fail(&tmp, "GUID %s does not match this FMU's %s", fmuGUID ? fmuGUID : "(null)", MODEL_GUID);
        return NULL;
    }
    inst = masfdi_calloc(&tmp, 1, sizeof *inst);
    if (!inst) return NULL;
    inst->cb = tmp.cb;
    inst->log_error = log_error;
    inst->name = masfdi_calloc(&tmp, strlen(tmp.name) + 1, 1);
    if (!inst->name) { masfdi_free(&tmp, inst); return NULL; }
    strcpy(inst->name, tmp.name);
    start_values(inst);
    if (!model_create(inst)) {
        masfdi_fail(inst, "out of memory");
        masfdi_free(&tmp, inst->name);
        masfdi_free(&tmp, inst);
        return NULL;
    }
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = c;
    fmi2CallbackFunctions cb;
    if (!inst) return;
    cb = inst->cb;
    model_destroy(inst);
    if (cb.freeMemory) { cb.freeMemory(inst->name); cb.freeMemory(inst); }
    else { free(inst->name); free(inst); }
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    Instance *inst = c;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (inst->failed) return fmi2Error;
    if (inst->phase != PHASE_INSTANTIATED) return masfdi_fail(inst, "fmi2SetupExperiment called after initialisation");
    inst->t0 = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *inst = c;
    if (inst->failed) return fmi2Error;
    if (inst->phase != PHASE_INSTANTIATED)
        return masfdi_fail(inst, "enterInitializationMode called twice (reset the instance first)");
    inst->phase = PHASE_INITIALIZING;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = c;
    if (inst->failed) return fmi2Error;
    if (inst->phase != PHASE_INITIALIZING)
        return masfdi_fail(inst, "exitInitializationMode called without enterInitializationMode");
    inst->phase = PHASE_RUNNING;
    return model_exit_initialization(inst);
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Instance *inst = c;
    if (inst->phase == PHASE_INSTANTIATED || inst->phase == PHASE_INITIALIZING)
        return masfdi_fail(inst, "terminate called before exitInitializationMode (FMI 2.0 allows it once the "
                                 "instance is initialised)");
    inst->phase = PHASE_TERMINATED;
    return inst->failed ? fmi2Error : fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = c;
    model_destroy(inst);
    start_values(inst);
    return model_create(inst) ? fmi2OK : masfdi_fail(inst, "out of memory");
}

/* ------------------------------------------------------------------ get / set */

static int bad_vr(Instance *inst, const char *fn, fmi2ValueReference vr, char type) {
    static const char *names[] = {"Real", "Integer", "Boolean"};
    if (vr >= NVARS) return masfdi_fail(inst, "%s: unknown value reference %u", fn, vr), 1;
    if (VAR_TYPE[vr] != type)
        return masfdi_fail(inst, "%s: %s (value reference %u) is not of type %s", fn, VAR_NAME[vr], vr,
                           names[type == 'R' ? 0 : type == 'I' ? 1 : 2]), 1;
    return 0;
}

static fmi2Status get(Instance *inst, const char *fn, const fmi2ValueReference vr[], size_t n, char type,
                      void *out) {
    size_t k;
    for (k = 0; k < n; k++)
        if (bad_vr(inst, fn, vr[k], type)) return fmi2Error;
    for (k = 0; k < n; k++) {
        double x = inst->v[vr[k]];
        if (type == 'R') ((fmi2Real *)out)[k] = x;
        else if (type == 'I') ((fmi2Integer *)out)[k] = (fmi2Integer)x;
        else ((fmi2Boolean *)out)[k] = x != 0.0 ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

static fmi2Status set(Instance *inst, const char *fn, const fmi2ValueReference vr[], size_t n, char type,
                      const void *in) {
    size_t k;
    if (inst->failed) return masfdi_fail(inst, "%s: instance is in an error state (%s)", fn, inst->reason);
    for (k = 0; k < n; k++) {
        char caus;
        if (bad_vr(inst, fn, vr[k], type)) return fmi2Error;
        caus = VAR_CAUSALITY[vr[k]];
        if (caus == 'o') return masfdi_fail(inst, "%s: %s is an output and cannot be set", fn, VAR_NAME[vr[k]]);
        if (caus == 'f' && inst->phase >= PHASE_RUNNING)
            return masfdi_fail(inst, "fixed parameter %s set after initialisation", VAR_NAME[vr[k]]);
        /* a parameter no model can use, refused at the call that sets it, not at a later doStep */
        if (type == 'R' && caus != 'i' && !isfinite(((const fmi2Real *)in)[k]))
            return masfdi_fail(inst, "%s: %s = %g refused: not a finite number", fn, VAR_NAME[vr[k]],
                               ((const fmi2Real *)in)[k]);
    }
    for (k = 0; k < n; k++) {
        double x;
        if (type == 'R') x = ((const fmi2Real *)in)[k];
        else if (type == 'I') x = (double)((const fmi2Integer *)in)[k];
        else x = ((const fmi2Boolean *)in)[k] ? 1.0 : 0.0;
        inst->v[vr[k]] = x;
    }
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[]) {
    return get(c, "fmi2GetReal", vr, n, 'R', value);
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[]) {
    return get(c, "fmi2GetInteger", vr, n, 'I', value);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[]) {
    return get(c, "fmi2GetBoolean", vr, n, 'B', value);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String value[]) {
    (void)value;
    return n ? masfdi_fail(c, "fmi2GetString: this FMU has no String variables (value reference %u)", vr[0])
             : fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[]) {
    return set(c, "fmi2SetReal", vr, n, 'R', value);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[]) {
    return set(c, "fmi2SetInteger", vr, n, 'I', value);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[]) {
    return set(c, "fmi2SetBoolean", vr, n, 'B', value);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[]) {
    (void)value;
    return n ? masfdi_fail(c, "fmi2SetString: this FMU has no String variables (value reference %u)", vr[0])
             : fmi2OK;
}

/* ------------------------------------------------------------------ stepping */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    Instance *inst = c;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (masfdi_step_refused(inst, communicationStepSize)) return fmi2Error;
    return model_do_step(inst, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    return masfdi_fail(c, "fmi2CancelStep: doStep never runs asynchronously here");
}

/* ------------------------------------------------------------------ not supported (the model
 * description says so: canGetAndSetFMUstate, providesDirectionalDerivative, ... are false) */

static fmi2Status unsupported(fmi2Component c, const char *fn) {
    return masfdi_fail(c, "%s is not supported by this FMU", fn);
}
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2GetFMUstate"); }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)s; return unsupported(c, "fmi2SetFMUstate"); }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)s; return unsupported(c, "fmi2FreeFMUstate"); }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) {
    (void)s; (void)n; return unsupported(c, "fmi2SerializedFMUstateSize");
}
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi2SerializeFMUstate");
}
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) {
    (void)s; (void)b; (void)n; return unsupported(c, "fmi2DeSerializeFMUstate");
}
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                        const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                        fmi2Real dz[]) {
    (void)u; (void)nu; (void)z; (void)nz; (void)dv; (void)dz;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr; (void)n; (void)order; (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s; (void)value; return unsupported(c, "fmi2GetStatus");
}
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    (void)s; (void)value; return unsupported(c, "fmi2GetRealStatus");
}
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s; (void)value; return unsupported(c, "fmi2GetIntegerStatus");
}
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)s; (void)value; return unsupported(c, "fmi2GetBooleanStatus");
}
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s; (void)value; return unsupported(c, "fmi2GetStringStatus");
}
