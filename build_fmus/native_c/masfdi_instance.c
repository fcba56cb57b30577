/* What the FMI 2.0 and FMI 3.0 layers (masfdi_fmi2.c, masfdi_fmi3.c) share: error reporting,
 * memory, the step checks. Status codes are FMI 2.0's, whose values FMI 3.0 keeps (OK 0 ...
 * Error 3). */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "masfdi_fmu.h"

fmi2Status masfdi_fail(Instance *inst, const char *fmt, ...) {
    char msg[512], line[1100];
    size_t i, j = 0;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
    if (!inst->failed) {
        inst->failed = 1;
        snprintf(inst->reason, sizeof inst->reason, "%s", msg);
    }
    /* The message is the logger's format string: pre-formatted with every % doubled, so that a
     * host which prints the format without formatting it still shows the reason. */
    for (i = 0; inst->name[i] && j < sizeof line - 4; i++) {
        if (inst->name[i] == '%') line[j++] = '%';
        line[j++] = inst->name[i];
    }
    line[j++] = ':';
    line[j++] = ' ';
    for (i = 0; msg[i] && j < sizeof line - 3; i++) {
        if (msg[i] == '%') line[j++] = '%';
        line[j++] = msg[i];
    }
    line[j] = 0;
    if (inst->log_error) inst->log_error(inst, line);
    return fmi2Error;
}

const char *masfdi_repr(double x, char *buf, int size) {
    int p;
    if (isnan(x)) return snprintf(buf, size, "nan"), buf;
    if (isinf(x)) return snprintf(buf, size, x > 0 ? "inf" : "-inf"), buf;
    for (p = 1; p <= 17; p++) {
        snprintf(buf, size, "%.*g", p, x);
        if (strtod(buf, NULL) == x) break;
    }
    return buf;
}

void *masfdi_calloc(Instance *inst, size_t n, size_t size) {
    if (inst->cb.allocateMemory) return inst->cb.allocateMemory(n ? n : 1, size);
    return calloc(n ? n : 1, size);
}

void masfdi_free(Instance *inst, void *p) {
    if (!p) return;
    if (inst->cb.freeMemory) inst->cb.freeMemory(p);
    else free(p);
}

long masfdi_steps_per(double duration, double h) {
    double ratio = duration / h, k = nearbyint(ratio); /* round half to even, as Python's round */
    if (!(k >= 1) || fabs(ratio - k) > 1e-9 * (ratio > 1.0 ? ratio : 1.0)) return 0;
    return (long)k;
}

long masfdi_first_step(double t0, double h) {
    double ratio = t0 / h, k = ceil(ratio - 1e-9 * (fabs(ratio) > 1.0 ? fabs(ratio) : 1.0));
    return k > 0 ? (long)k : 0;
}

int masfdi_step_refused(Instance *inst, double h) {
    char b[32];
    if (inst->failed) return masfdi_fail(inst, "instance is in an error state (%s); reset it", inst->reason), 1;
    if (inst->phase == PHASE_TERMINATED) return masfdi_fail(inst, "doStep called after fmi2Terminate"), 1;
    if (inst->phase != PHASE_RUNNING) return masfdi_fail(inst, "doStep called before exitInitializationMode"), 1;
    if (!(isfinite(h) && h > 0))
        return masfdi_fail(inst, "communication step size must be positive and finite, got %s",
                           masfdi_repr(h, b, sizeof b)), 1;
    return 0;
}

