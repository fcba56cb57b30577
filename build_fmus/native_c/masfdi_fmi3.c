/* The FMI 3.0 Co-Simulation interface of a native masfdi FMU, on the same model (masfdi_<role>.c)
 * and helpers (masfdi_instance.c) as the FMI 2.0 layer. Vectors and matrices are array variables
 * (y, u, xhat, r, J, flag, x0, fault_amplitude_1 ...): model.h maps each FMI 3.0 value reference to
 * the model's scalars (V3_OFFSET, V3_SCALARS, row-major). No event mode, no configuration mode,
 * no FMU state: those calls are refused. Every refusal is fmi3Error with the reason on the
 * logger; the instance then stays failed until fmi3Reset. */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "fmi3Functions.h"
#include "masfdi_fmu.h"

static void log_error(Instance *inst, const char *line) {
    fmi3LogMessageCallback log = (fmi3LogMessageCallback)inst->log3;
    if (log) log(inst->host, fmi3Error, "logStatusError", line);
}

static fmi3Status unsupported(fmi3Instance c, const char *fn) {
    return (fmi3Status)masfdi_fail(c, "%s is not supported by this FMU", fn);
}

/* ------------------------------------------------------------------ life cycle */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)instance; (void)loggingOn; (void)nCategories; (void)categories;
    return fmi3OK; /* errors are always logged; there is nothing else to log */
}

static void start_values(Instance *inst) {
    memcpy(inst->v, VAR_START, sizeof inst->v);
    inst->phase = PHASE_INSTANTIATED;
    inst->failed = 0;
    inst->reason[0] = 0;
    inst->t0 = 0.0;
    inst->time = 0.0;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance tmp, *inst;
    (void)resourcePath; (void)visible; (void)loggingOn; (void)earlyReturnAllowed;
    (void)requiredIntermediateVariables; (void)intermediateUpdate;
    memset(&tmp, 0, sizeof tmp);
    tmp.host = instanceEnvironment;
    tmp.log3 = (void *)logMessage;
    tmp.log_error = log_error;
    tmp.name = (char *)(instanceName ? instanceName : "?");
    if (eventModeUsed) {
        masfdi_fail(&tmp, "this FMU has no event mode (hasEventMode=\"false\")");
        return NULL;
    }
    if (nRequiredIntermediateVariables) {
        masfdi_fail(&tmp, "this FMU provides no intermediate variables");
        return NULL;
    }
    if (!instantiationToken || strcmp(instantiationToken, MODEL_GUID) != 0) {
        masfdi_fail(&tmp, "instantiation token %s does not match this FMU's %s",
                    instantiationToken ? instantiationToken : "(null)", MODEL_GUID);
        return NULL;
    }
    inst = calloc(1, sizeof *inst);
    if (!inst) return NULL;
    *inst = tmp;
    inst->name = malloc(strlen(tmp.name) + 1);
    if (!inst->name) { free(inst); return NULL; }
    strcpy(inst->name, tmp.name);
    start_values(inst);
    if (!model_create(inst)) {
        masfdi_fail(inst, "out of memory");
        free(inst->name);
        free(inst);
        return NULL;
    }
    return inst;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    Instance tmp;
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    memset(&tmp, 0, sizeof tmp);
    tmp.host = instanceEnvironment;
    tmp.log3 = (void *)logMessage;
    tmp.log_error = log_error;
    tmp.name = (char *)(instanceName ? instanceName : "?");
    masfdi_fail(&tmp, "this FMU supports Co-Simulation only");
    return NULL;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible,
                                               fmi3Boolean loggingOn, fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    return fmi3InstantiateModelExchange(instanceName, instantiationToken, resourcePath, visible, loggingOn,
                                        instanceEnvironment, logMessage);
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *inst = instance;
    if (!inst) return;
    model_destroy(inst);
    free(inst->name);
    free(inst);
}

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Instance *inst = instance;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (inst->failed) return fmi3Error;
    if (inst->phase != PHASE_INSTANTIATED)
        return (fmi3Status)masfdi_fail(inst, "enterInitializationMode called twice (reset the instance first)");
    inst->t0 = startTime;
    inst->time = startTime;
    inst->phase = PHASE_INITIALIZING;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Instance *inst = instance;
    if (inst->failed) return fmi3Error;
    if (inst->phase != PHASE_INITIALIZING)
        return (fmi3Status)masfdi_fail(inst, "exitInitializationMode called without enterInitializationMode");
    inst->phase = PHASE_RUNNING; /* no event mode: straight into step mode */
    return (fmi3Status)model_exit_initialization(inst);
}

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    return (fmi3Status)masfdi_fail(instance, "fmi3EnterStepMode: this FMU has no event mode; it is in step mode "
                                             "after fmi3ExitInitializationMode");
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    Instance *inst = instance;
    if (inst->phase == PHASE_INSTANTIATED || inst->phase == PHASE_INITIALIZING)
        return (fmi3Status)masfdi_fail(inst, "terminate called before exitInitializationMode (FMI 3.0 allows it "
                                             "once the instance is initialised)");
    inst->phase = PHASE_TERMINATED;
    return inst->failed ? fmi3Error : fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    Instance *inst = instance;
    model_destroy(inst);
    start_values(inst);
    return model_create(inst) ? fmi3OK : (fmi3Status)masfdi_fail(inst, "out of memory");
}

/* ------------------------------------------------------------------ get / set (arrays) */

static const char *type_name(char type) {
    return type == 'R' ? "Float64" : type == 'I' ? "Int32" : "Boolean";
}

/* The scalars of value references vr[0..n) of one type, in order; -1 if one is refused. */
static long count(Instance *inst, const char *fn, const fmi3ValueReference vr[], size_t n, char type) {
    size_t k;
    long total = 0;
    for (k = 0; k < n; k++) {
        if (vr[k] == VR3_TIME && type == 'R') { total += 1; continue; }
        if (vr[k] >= NV3) return masfdi_fail(inst, "%s: unknown value reference %u", fn, vr[k]), -1;
        if (V3_TYPE[vr[k]] != type)
            return masfdi_fail(inst, "%s: %s (value reference %u) is not of type %s", fn, V3_NAME[vr[k]], vr[k],
                               type_name(type)), -1;
        total += (long)(V3_OFFSET[vr[k] + 1] - V3_OFFSET[vr[k]]);
    }
    return total;
}

static fmi3Status get(Instance *inst, const char *fn, const fmi3ValueReference vr[], size_t n, char type,
                      void *out, size_t nValues) {
    size_t k, j = 0;
    unsigned s;
    long total = count(inst, fn, vr, n, type);
    if (total < 0) return fmi3Error;
    if ((size_t)total != nValues)
        return (fmi3Status)masfdi_fail(inst, "%s: %ld values for these value references, nValues is %lu", fn, total,
                                       (unsigned long)nValues);
    for (k = 0; k < n; k++) {
        if (vr[k] == VR3_TIME && type == 'R') { ((fmi3Float64 *)out)[j++] = inst->time; continue; }
        for (s = V3_OFFSET[vr[k]]; s < V3_OFFSET[vr[k] + 1]; s++, j++) {
            double x = inst->v[V3_SCALARS[s]];
            if (type == 'R') ((fmi3Float64 *)out)[j] = x;
            else if (type == 'I') ((fmi3Int32 *)out)[j] = (fmi3Int32)x;
            else ((fmi3Boolean *)out)[j] = x != 0.0;
        }
    }
    return fmi3OK;
}

static fmi3Status set(Instance *inst, const char *fn, const fmi3ValueReference vr[], size_t n, char type,
                      const void *in, size_t nValues) {
    size_t k, j = 0;
    unsigned s;
    long total;
    if (inst->failed) return (fmi3Status)masfdi_fail(inst, "%s: instance is in an error state (%s)", fn, inst->reason);
    total = count(inst, fn, vr, n, type);
    if (total < 0) return fmi3Error;
    if ((size_t)total != nValues)
        return (fmi3Status)masfdi_fail(inst, "%s: %ld values for these value references, nValues is %lu", fn, total,
                                       (unsigned long)nValues);
    for (k = 0; k < n; k++) {
        char caus;
        if (vr[k] == VR3_TIME) return (fmi3Status)masfdi_fail(inst, "%s: time cannot be set", fn);
        caus = V3_CAUSALITY[vr[k]];
        if (caus == 'o') return (fmi3Status)masfdi_fail(inst, "%s: %s is an output and cannot be set", fn, V3_NAME[vr[k]]);
        if (caus == 'f' && inst->phase >= PHASE_RUNNING)
            return (fmi3Status)masfdi_fail(inst, "fixed parameter %s set after initialisation", V3_NAME[vr[k]]);
    }
    for (k = 0; k < n; k++)
        for (s = V3_OFFSET[vr[k]]; s < V3_OFFSET[vr[k] + 1]; s++, j++) {
            double x;
            if (type == 'R') x = ((const fmi3Float64 *)in)[j];
            else if (type == 'I') x = (double)((const fmi3Int32 *)in)[j];
            else x = ((const fmi3Boolean *)in)[j] ? 1.0 : 0.0;
            inst->v[V3_SCALARS[s]] = x;
        }
    return fmi3OK;
}

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    return get(instance, "fmi3GetFloat64", valueReferences, nValueReferences, 'R', values, nValues);
}
fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues) {
    return get(instance, "fmi3GetInt32", valueReferences, nValueReferences, 'I', values, nValues);
}
fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Boolean values[], size_t nValues) {
    return get(instance, "fmi3GetBoolean", valueReferences, nValueReferences, 'B', values, nValues);
}
fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    return set(instance, "fmi3SetFloat64", valueReferences, nValueReferences, 'R', values, nValues);
}
fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues) {
    return set(instance, "fmi3SetInt32", valueReferences, nValueReferences, 'I', values, nValues);
}
fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Boolean values[], size_t nValues) {
    return set(instance, "fmi3SetBoolean", valueReferences, nValueReferences, 'B', values, nValues);
}

/* ------------------------------------------------------------------ stepping */

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    Instance *inst = instance;
    fmi3Status status;
    (void)noSetFMUStatePriorToCurrentPoint;
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = currentCommunicationPoint;
    if (masfdi_step_refused(inst, communicationStepSize)) return fmi3Error;
    status = (fmi3Status)model_do_step(inst, currentCommunicationPoint, communicationStepSize);
    if (status <= fmi3Warning) {
        inst->time = currentCommunicationPoint + communicationStepSize;
        if (lastSuccessfulTime) *lastSuccessfulTime = inst->time;
    }
    return status;
}

/* ------------------------------------------------------------------ not supported (the model
 * description says so: no event mode, no FMU state, no derivatives, no clocks) */

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterEventMode");
}
fmi3Status fmi3GetFloat32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float32 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetFloat32");
}
fmi3Status fmi3GetInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int8 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetInt8");
}
fmi3Status fmi3GetUInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt8 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetUInt8");
}
fmi3Status fmi3GetInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int16 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetInt16");
}
fmi3Status fmi3GetUInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt16 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetUInt16");
}
fmi3Status fmi3GetUInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt32 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetUInt32");
}
fmi3Status fmi3GetInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Int64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetInt64");
}
fmi3Status fmi3GetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetUInt64");
}
fmi3Status fmi3GetString(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3String values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetString");
}
fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)valueSizes; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetBinary");
}
fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Clock values[]) {
    (void)valueReferences; (void)nValueReferences; (void)values;
    return unsupported(instance, "fmi3GetClock");
}
fmi3Status fmi3SetFloat32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float32 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetFloat32");
}
fmi3Status fmi3SetInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int8 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetInt8");
}
fmi3Status fmi3SetUInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt8 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetUInt8");
}
fmi3Status fmi3SetInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int16 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetInt16");
}
fmi3Status fmi3SetUInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt16 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetUInt16");
}
fmi3Status fmi3SetUInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt32 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetUInt32");
}
fmi3Status fmi3SetInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetInt64");
}
fmi3Status fmi3SetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetUInt64");
}
fmi3Status fmi3SetString(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3String values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetString");
}
fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)valueSizes; (void)values; (void)nValues;
    return unsupported(instance, "fmi3SetBinary");
}
fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Clock values[]) {
    (void)valueReferences; (void)nValueReferences; (void)values;
    return unsupported(instance, "fmi3SetClock");
}
fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference, size_t* nDependencies) {
    (void)valueReference; (void)nDependencies;
    return unsupported(instance, "fmi3GetNumberOfVariableDependencies");
}
fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent, size_t elementIndicesOfDependent[], fmi3ValueReference independents[], size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    return unsupported(instance, "fmi3GetVariableDependencies");
}
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
    (void)FMUState;
    return unsupported(instance, "fmi3GetFMUState");
}
fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    (void)FMUState;
    return unsupported(instance, "fmi3SetFMUState");
}
fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
    (void)FMUState;
    return unsupported(instance, "fmi3FreeFMUState");
}
fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t* size) {
    (void)FMUState; (void)size;
    return unsupported(instance, "fmi3SerializedFMUStateSize");
}
fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    (void)FMUState; (void)serializedState; (void)size;
    return unsupported(instance, "fmi3SerializeFMUState");
}
fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size, fmi3FMUState* FMUState) {
    (void)serializedState; (void)size; (void)FMUState;
    return unsupported(instance, "fmi3DeserializeFMUState");
}
fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    return unsupported(instance, "fmi3GetDirectionalDerivative");
}
fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity; (void)nSensitivity;
    return unsupported(instance, "fmi3GetAdjointDerivative");
}
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterConfigurationMode");
}
fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3ExitConfigurationMode");
}
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals; (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalDecimal");
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions; (void)qualifiers;
    return unsupported(instance, "fmi3GetIntervalFraction");
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return unsupported(instance, "fmi3GetShiftDecimal");
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3GetShiftFraction");
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)nValueReferences; (void)intervals;
    return unsupported(instance, "fmi3SetIntervalDecimal");
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3SetIntervalFraction");
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)nValueReferences; (void)shifts;
    return unsupported(instance, "fmi3SetShiftDecimal");
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)nValueReferences; (void)counters; (void)resolutions;
    return unsupported(instance, "fmi3SetShiftFraction");
}
fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    return unsupported(instance, "fmi3EvaluateDiscreteStates");
}
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean* discreteStatesNeedUpdate, fmi3Boolean* terminateSimulation, fmi3Boolean* nominalsOfContinuousStatesChanged, fmi3Boolean* valuesOfContinuousStatesChanged, fmi3Boolean* nextEventTimeDefined, fmi3Float64* nextEventTime) {
    (void)discreteStatesNeedUpdate; (void)terminateSimulation; (void)nominalsOfContinuousStatesChanged; (void)valuesOfContinuousStatesChanged; (void)nextEventTimeDefined; (void)nextEventTime;
    return unsupported(instance, "fmi3UpdateDiscreteStates");
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    return unsupported(instance, "fmi3EnterContinuousTimeMode");
}
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean* enterEventMode, fmi3Boolean* terminateSimulation) {
    (void)noSetFMUStatePriorToCurrentPoint; (void)enterEventMode; (void)terminateSimulation;
    return unsupported(instance, "fmi3CompletedIntegratorStep");
}
fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    (void)time;
    return unsupported(instance, "fmi3SetTime");
}
fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3SetContinuousStates");
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates) {
    (void)derivatives; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStateDerivatives");
}
fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    (void)eventIndicators; (void)nEventIndicators;
    return unsupported(instance, "fmi3GetEventIndicators");
}
fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    (void)continuousStates; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetContinuousStates");
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    (void)nominals; (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNominalsOfContinuousStates");
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t* nEventIndicators) {
    (void)nEventIndicators;
    return unsupported(instance, "fmi3GetNumberOfEventIndicators");
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t* nContinuousStates) {
    (void)nContinuousStates;
    return unsupported(instance, "fmi3GetNumberOfContinuousStates");
}
fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[], size_t nValues) {
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    return unsupported(instance, "fmi3GetOutputDerivatives");
}
fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime) {
    (void)clockReference; (void)activationTime;
    return unsupported(instance, "fmi3ActivateModelPartition");
}
