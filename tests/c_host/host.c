/* A minimal FMI 2.0 co-simulation host in plain C99: what a non-Python tool does with an FMU.
 *
 *   host PLAN CSV
 *
 * PLAN is a text file (written by tests/test_c_host.py from network.json), one record per line:
 *   step H                                 communication step
 *   stop T                                 stop time; the run takes round(T / H) steps
 *   fmu NAME GUID MODEL_IDENTIFIER DIR     an unzipped FMU (DIR is the rest of the line)
 *   set K TYPE VR VALUE                    a parameter of FMU K (0-based, in fmu order); TYPE R, I or B
 *   connect K TYPE VR -> K2 VR2            output VR of FMU K feeds input VR2 of FMU K2
 *   record K VR COLUMN                     a Real output written to CSV
 *
 * Stepping is Jacobi coupling, as orchestrator/master.py does it: every FMU steps [t_k, t_k + h)
 * with the inputs set at t_k; then every connected output is read; then every input is written.
 * t_k = k * h, never an accumulated sum. At the end: fmi2Terminate, fmi2FreeInstance and dlclose
 * of every FMU, then exit 0; any FMI status above fmi2Warning exits 1 with one line on stderr.
 */
#define _POSIX_C_SOURCE 200809L
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MAX_FMUS 64
#define MAX_LINKS 4096
#define MAX_RECORDS 1024
#define LINE 4096

typedef struct {
    char name[256];
    char guid[128];
    char model_identifier[256];
    char dir[LINE];
    void *library;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2SetupExperimentTYPE *setup_experiment;
    fmi2EnterInitializationModeTYPE *enter_initialization_mode;
    fmi2ExitInitializationModeTYPE *exit_initialization_mode;
    fmi2DoStepTYPE *do_step;
    fmi2TerminateTYPE *terminate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2GetRealTYPE *get_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2GetBooleanTYPE *get_boolean;
    fmi2SetRealTYPE *set_real;
    fmi2SetIntegerTYPE *set_integer;
    fmi2SetBooleanTYPE *set_boolean;
} Fmu;

typedef struct {
    int fmu;
    char type;
    fmi2ValueReference vr;
    char value[64];
} Setting;

typedef struct {
    int src, dst;
    char type;
    fmi2ValueReference src_vr, dst_vr;
    fmi2Real real;
    fmi2Integer integer; /* also holds Booleans */
} Link;

typedef struct {
    int fmu;
    fmi2ValueReference vr;
    char column[256];
} Record;

static Fmu fmus[MAX_FMUS];
static Setting settings[MAX_LINKS];
static Link links[MAX_LINKS];
static Record records[MAX_RECORDS];
static int n_fmus, n_settings, n_links, n_records;
static double step_size = -1.0, stop_time = -1.0;

static void logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status,
                   fmi2String category, fmi2String message, ...)
{
    (void)env;
    if (status >= fmi2Warning) /* what explains a failure; the FMUs log nothing else unasked */
        fprintf(stderr, "[%s] %s: %s\n", category ? category : "", instance ? instance : "", message);
}

static fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static int fail(const char *format, ...)
{
    va_list args;
    va_start(args, format);
    fputs("host: ", stderr);
    vfprintf(stderr, format, args);
    fputc('\n', stderr);
    va_end(args);
    return 1;
}

static int check(fmi2Status status, const Fmu *f, const char *function, double t)
{
    if (status > fmi2Warning)
        return fail("%s: %s at t = %.17g returned status %d", f->name, function, t, (int)status);
    return 0;
}

static int read_plan(const char *path)
{
    FILE *in = fopen(path, "r");
    char line[LINE];
    int number = 0;
    if (!in)
        return fail("%s: cannot open", path);
    while (fgets(line, sizeof line, in)) {
        char word[32];
        int used = 0;
        number++;
        line[strcspn(line, "\r\n")] = '\0';
        if (sscanf(line, "%31s%n", word, &used) != 1)
            continue;
        if (strcmp(word, "step") == 0 && sscanf(line + used, "%lf", &step_size) == 1) {
        } else if (strcmp(word, "stop") == 0 && sscanf(line + used, "%lf", &stop_time) == 1) {
        } else if (strcmp(word, "fmu") == 0 && n_fmus < MAX_FMUS) {
            Fmu *f = &fmus[n_fmus];
            int dir_at = 0;
            if (sscanf(line + used, "%255s %127s %255s %n", f->name, f->guid, f->model_identifier, &dir_at) != 3
                || line[used + dir_at] == '\0')
                goto bad;
            snprintf(f->dir, sizeof f->dir, "%s", line + used + dir_at);
            n_fmus++;
        } else if (strcmp(word, "set") == 0 && n_settings < MAX_LINKS) {
            Setting *s = &settings[n_settings];
            if (sscanf(line + used, "%d %c %u %63s", &s->fmu, &s->type, &s->vr, s->value) != 4)
                goto bad;
            n_settings++;
        } else if (strcmp(word, "connect") == 0 && n_links < MAX_LINKS) {
            Link *k = &links[n_links];
            if (sscanf(line + used, "%d %c %u -> %d %u", &k->src, &k->type, &k->src_vr, &k->dst, &k->dst_vr) != 5)
                goto bad;
            n_links++;
        } else if (strcmp(word, "record") == 0 && n_records < MAX_RECORDS) {
            Record *r = &records[n_records];
            if (sscanf(line + used, "%d %u %255s", &r->fmu, &r->vr, r->column) != 3)
                goto bad;
            n_records++;
        } else {
            goto bad;
        }
    }
    fclose(in);
    if (!(step_size > 0) || !(stop_time > 0) || n_fmus == 0)
        return fail("%s: needs step > 0, stop > 0 and at least one fmu", path);
    for (int i = 0; i < n_settings; i++)
        if (settings[i].fmu < 0 || settings[i].fmu >= n_fmus || !strchr("RIB", settings[i].type))
            return fail("%s: set %d has an unknown FMU or type", path, i);
    for (int i = 0; i < n_links; i++)
        if (links[i].src < 0 || links[i].src >= n_fmus || links[i].dst < 0 || links[i].dst >= n_fmus
            || !strchr("RIB", links[i].type))
            return fail("%s: connect %d has an unknown FMU or type", path, i);
    for (int i = 0; i < n_records; i++)
        if (records[i].fmu < 0 || records[i].fmu >= n_fmus)
            return fail("%s: record names FMU %d of %d", path, records[i].fmu, n_fmus);
    return 0;
bad:
    fclose(in);
    return fail("%s:%d: cannot read '%s'", path, number, line);
}

static void *symbol(Fmu *f, const char *name, int *missing)
{
    void *p = dlsym(f->library, name);
    if (!p) {
        fail("%s: %s not exported by its binary", f->name, name);
        *missing = 1;
    }
    return p;
}

static int load(Fmu *f)
{
    char path[LINE + 512];
    int missing = 0;
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", f->dir, f->model_identifier);
    f->library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!f->library)
        return fail("%s: dlopen failed: %s", f->name, dlerror());
    f->instantiate = (fmi2InstantiateTYPE *)symbol(f, "fmi2Instantiate", &missing);
    f->setup_experiment = (fmi2SetupExperimentTYPE *)symbol(f, "fmi2SetupExperiment", &missing);
    f->enter_initialization_mode = (fmi2EnterInitializationModeTYPE *)symbol(f, "fmi2EnterInitializationMode", &missing);
    f->exit_initialization_mode = (fmi2ExitInitializationModeTYPE *)symbol(f, "fmi2ExitInitializationMode", &missing);
    f->do_step = (fmi2DoStepTYPE *)symbol(f, "fmi2DoStep", &missing);
    f->terminate = (fmi2TerminateTYPE *)symbol(f, "fmi2Terminate", &missing);
    f->free_instance = (fmi2FreeInstanceTYPE *)symbol(f, "fmi2FreeInstance", &missing);
    f->get_real = (fmi2GetRealTYPE *)symbol(f, "fmi2GetReal", &missing);
    f->get_integer = (fmi2GetIntegerTYPE *)symbol(f, "fmi2GetInteger", &missing);
    f->get_boolean = (fmi2GetBooleanTYPE *)symbol(f, "fmi2GetBoolean", &missing);
    f->set_real = (fmi2SetRealTYPE *)symbol(f, "fmi2SetReal", &missing);
    f->set_integer = (fmi2SetIntegerTYPE *)symbol(f, "fmi2SetInteger", &missing);
    f->set_boolean = (fmi2SetBooleanTYPE *)symbol(f, "fmi2SetBoolean", &missing);
    if (missing)
        return 1;
    /* FMI 2.0 wants a URI; this host writes the plain file form, spaces as %20. */
    char uri[3 * LINE + 32];
    size_t n = (size_t)snprintf(uri, sizeof uri, "file://");
    for (const char *p = f->dir; *p && n + 4 < sizeof uri; p++)
        n += (size_t)(*p == ' ' ? snprintf(uri + n, sizeof uri - n, "%%20") : snprintf(uri + n, sizeof uri - n, "%c", *p));
    snprintf(uri + n, sizeof uri - n, "/resources");
    f->c = f->instantiate(f->name, fmi2CoSimulation, f->guid, uri, &callbacks, fmi2False, fmi2True);
    if (!f->c)
        return fail("%s: fmi2Instantiate returned NULL", f->name);
    return 0;
}

static fmi2Status get_link(Link *k)
{
    Fmu *f = &fmus[k->src];
    switch (k->type) {
    case 'R': return f->get_real(f->c, &k->src_vr, 1, &k->real);
    case 'I': return f->get_integer(f->c, &k->src_vr, 1, &k->integer);
    default: return f->get_boolean(f->c, &k->src_vr, 1, &k->integer);
    }
}

static fmi2Status set_link(Link *k)
{
    Fmu *f = &fmus[k->dst];
    switch (k->type) {
    case 'R': return f->set_real(f->c, &k->dst_vr, 1, &k->real);
    case 'I': return f->set_integer(f->c, &k->dst_vr, 1, &k->integer);
    default: return f->set_boolean(f->c, &k->dst_vr, 1, &k->integer);
    }
}

static int apply_setting(const Setting *s)
{
    Fmu *f = &fmus[s->fmu];
    char *end = NULL;
    if (s->type == 'R') {
        fmi2Real v = strtod(s->value, &end);
        return check(f->set_real(f->c, &s->vr, 1, &v), f, "fmi2SetReal (parameter)", 0.0);
    }
    long v = strtol(s->value, &end, 10);
    fmi2Integer i = (fmi2Integer)v;
    if (s->type == 'I')
        return check(f->set_integer(f->c, &s->vr, 1, &i), f, "fmi2SetInteger (parameter)", 0.0);
    return check(f->set_boolean(f->c, &s->vr, 1, &i), f, "fmi2SetBoolean (parameter)", 0.0);
}

static int exchange(double t)
{
    for (int i = 0; i < n_links; i++)
        if (check(get_link(&links[i]), &fmus[links[i].src], "fmi2Get*", t))
            return 1;
    for (int i = 0; i < n_links; i++)
        if (check(set_link(&links[i]), &fmus[links[i].dst], "fmi2Set*", t))
            return 1;
    return 0;
}

static int write_row(FILE *out, double t)
{
    fprintf(out, "%.17g", t);
    for (int i = 0; i < n_records; i++) {
        Fmu *f = &fmus[records[i].fmu];
        fmi2Real v;
        if (check(f->get_real(f->c, &records[i].vr, 1, &v), f, "fmi2GetReal (record)", t))
            return 1;
        fprintf(out, ",%.17g", v);
    }
    fputc('\n', out);
    return 0;
}

static int run(FILE *out)
{
    long steps = lround(stop_time / step_size);
    for (int i = 0; i < n_fmus; i++)
        if (load(&fmus[i]))
            return 1;
    for (int i = 0; i < n_settings; i++)
        if (apply_setting(&settings[i]))
            return 1;
    for (int i = 0; i < n_fmus; i++) {
        Fmu *f = &fmus[i];
        if (check(f->setup_experiment(f->c, fmi2False, 0.0, 0.0, fmi2True, stop_time), f, "fmi2SetupExperiment", 0.0)
            || check(f->enter_initialization_mode(f->c), f, "fmi2EnterInitializationMode", 0.0)
            || check(f->exit_initialization_mode(f->c), f, "fmi2ExitInitializationMode", 0.0))
            return 1;
    }
    fprintf(out, "time");
    for (int i = 0; i < n_records; i++)
        fprintf(out, ",%s", records[i].column);
    fputc('\n', out);
    if (exchange(0.0) || write_row(out, 0.0))
        return 1;
    for (long k = 0; k < steps; k++) {
        double t = (double)k * step_size;
        for (int i = 0; i < n_fmus; i++)
            if (check(fmus[i].do_step(fmus[i].c, t, step_size, fmi2True), &fmus[i], "fmi2DoStep", t))
                return 1;
        if (exchange((double)(k + 1) * step_size) || write_row(out, (double)(k + 1) * step_size))
            return 1;
    }
    for (int i = 0; i < n_fmus; i++)
        if (check(fmus[i].terminate(fmus[i].c), &fmus[i], "fmi2Terminate", stop_time))
            return 1;
    return 0;
}

static int release(void)
{
    int failed = 0;
    for (int i = 0; i < n_fmus; i++) {
        if (fmus[i].c)
            fmus[i].free_instance(fmus[i].c);
        fmus[i].c = NULL;
    }
    for (int i = n_fmus - 1; i >= 0; i--) {
        if (fmus[i].library && dlclose(fmus[i].library) != 0)
            failed = fail("%s: dlclose failed: %s", fmus[i].name, dlerror());
        fmus[i].library = NULL;
    }
    return failed;
}

int main(int argc, char **argv)
{
    if (argc != 3)
        return fail("usage: host PLAN CSV");
    if (read_plan(argv[1]))
        return 1;
    FILE *out = fopen(argv[2], "w");
    if (!out)
        return fail("%s: cannot write", argv[2]);
    int failed = run(out);
    if (fclose(out) != 0)
        failed = fail("%s: write failed", argv[2]);
    if (release())
        failed = 1;
    return failed;
}
