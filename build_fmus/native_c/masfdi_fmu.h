/* What the FMI layer (masfdi_fmi2.c or masfdi_fmi3.c, with masfdi_instance.c) and one role's model (masfdi_<role>.c) share.
 * model.h, generated per FMU by build_fmus/native.py, holds the variables (value reference ->
 * type, causality, start value, name) and the role's constants (matrices baked in). */
#ifndef MASFDI_FMU_H
#define MASFDI_FMU_H
#include "fmi2Functions.h"
#include "model.h"

enum { PHASE_INSTANTIATED, PHASE_INITIALIZING, PHASE_RUNNING, PHASE_TERMINATED };

typedef struct Model Model;

typedef struct Instance {
    fmi2CallbackFunctions cb;  /* FMI 2.0 only; an FMI 3.0 instance has host/log3 and no memory callbacks */
    void (*log_error)(struct Instance *inst, const char *line);  /* the layer's logger */
    void *host;               /* FMI 3.0: the instanceEnvironment */
    void *log3;               /* FMI 3.0: the fmi3LogMessageCallback */
    char *name;
    int phase;
    int failed;               /* an error was reported; only fmi2Reset or fmi2FreeInstance help */
    char reason[512];         /* the first error */
    double t0;
    double time;              /* FMI 3.0: the independent variable after the last step */
    double v[NVARS];          /* every variable by value reference; Integer and Boolean as whole doubles */
    Model *model;
} Instance;

/* Report an error on the logger (category logStatusError) and put the instance in the error
 * state; returns fmi2Error. printf-style. */
fmi2Status masfdi_fail(Instance *inst, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;
/* Shortest decimal that reads back as x (Python's repr), into buf. */
const char *masfdi_repr(double x, char *buf, int size);
void *masfdi_calloc(Instance *inst, size_t n, size_t size);
void masfdi_free(Instance *inst, void *p);
/* Whole number of steps of size h in duration (masfdi.runtime.steps_per), or 0 if it is not one. */
long masfdi_steps_per(double duration, double h);
/* The first step k >= 0 whose time k h has reached t0 (masfdi.runtime.first_step, the same operations). */
long masfdi_first_step(double t0, double h);
/* doStep refusals every role shares (error state, phase, step size); 0 if none. */
int masfdi_step_refused(Instance *inst, double h);

/* One role's model. model_create is called by fmi2Instantiate (and by fmi2Reset after
 * model_destroy): it sets the outputs' instantiation values. */
int model_create(Instance *inst);
void model_destroy(Instance *inst);
fmi2Status model_exit_initialization(Instance *inst);
fmi2Status model_do_step(Instance *inst, double t, double h);
#endif
