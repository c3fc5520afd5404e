/*
 * The model-independent core of the FMUs made by fmus/build.py, shared by the FMI 2.0 and FMI 3.0
 * layers (fmi2Functions.c, fmi3Functions.c), as the Reference FMUs split cosimulation.c from their
 * fmiNFunctions.c.
 *
 * The core knows no model: everything model-specific comes from two generated files,
 *   model_config.h   sizes, value-reference layout, names, start values, parameter bounds, token
 *   model_functions.c  CasADi-generated C of four functions:
 *     model_rhs(x[NX], u[NU], p[NP])       -> xdot[NX]
 *     model_step(x, u, p, h)               -> x after one integrator sub-step of h seconds
 *     model_outputs(x, u, p)               -> y[NY] (outputs, then locals, in declaration order)
 *     model_jac(x, u, p)                   -> d(xdot, y)/d(x, u), dense (NX+NY) x (NX+NU)
 *
 * Value references (generated layout, contiguous blocks): states, their derivatives, inputs,
 * computed outputs, parameters, and the integrator sub-step. Time is in seconds.
 */
#ifndef FMI_CORE_H
#define FMI_CORE_H

#include <stddef.h>

#include "model_config.h"
#include "model_functions.h"

#if defined(__GNUC__)
#pragma GCC visibility push(hidden)
#endif

typedef enum { CORE_OK = 0, CORE_WARNING = 1, CORE_DISCARD = 2, CORE_ERROR = 3, CORE_FATAL = 4 } CoreStatus;
typedef enum { CORE_CS = 0, CORE_ME = 1 } CoreKind;

typedef enum {
    PHASE_INSTANTIATED = 0,
    PHASE_INITIALIZATION = 1,
    PHASE_STEP = 2,          /* CS: step complete; ME: event mode or continuous-time mode */
    PHASE_TERMINATED = 3,
    PHASE_ERROR = 4
} Phase;

#define M_INST (1u << PHASE_INSTANTIATED)
#define M_INIT (1u << PHASE_INITIALIZATION)
#define M_STEP (1u << PHASE_STEP)
#define M_TERM (1u << PHASE_TERMINATED)
#define M_ERR (1u << PHASE_ERROR)
#define M_ANY (M_INST | M_INIT | M_STEP | M_TERM | M_ERR)

/* Everything that defines the simulation state: copied by get-FMU-state and serialized. */
typedef struct {
    double time;
    double x[M_NX];
    double u[M_NU > 0 ? M_NU : 1];
    double p[M_NP > 0 ? M_NP : 1];
    double substep_s;
    double phase;            /* a Phase, stored as double so the serialized form is all doubles */
    double continuous_mode;  /* ME: 1 in continuous-time mode, 0 in event mode */
    double stop_time;        /* the host's stop time, +inf when not defined */
} ModelData;

#define CORE_N_DATA_DOUBLES (sizeof(ModelData) / sizeof(double))
#define CORE_STATE_MAGIC 0x464D55434F524502ULL  /* "FMUCORE" + format version 2 */
#define CORE_SERIALIZED_SIZE (2 * sizeof(unsigned long long) + sizeof(ModelData))

/* Log categories (modelDescription.xml <LogCategories>, same order). */
enum { LOG_EVENTS = 1u, LOG_WARNING = 2u, LOG_ERROR = 4u, LOG_ALL = 8u };
#define CORE_N_LOG_CATEGORIES 4
extern const char *const CORE_LOG_CATEGORY_NAMES[CORE_N_LOG_CATEGORIES];

struct Instance;
/* The layer's logger: status, category name and the formatted message. */
typedef void (*CoreLogger)(struct Instance *c, CoreStatus status, const char *category, const char *message);

typedef struct Instance {
    ModelData d;
    CoreKind kind;
    char *instance_name;
    CoreLogger logger;
    void *layer;               /* the FMI layer's own data (callbacks, environment) */
    int logging_on;
    unsigned log_mask;
    /* caches, invalidated by every change of x, u or p */
    int outputs_valid;
    double y[M_NY > 0 ? M_NY : 1];
    int xdot_valid;
    double xdot[M_NX > 0 ? M_NX : 1];
    /* CasADi work arrays, per instance so that instances are independent and re-entrant */
    const casadi_real *arg[M_SZ_ARG];
    casadi_real *res[M_SZ_RES];
    casadi_int iw[M_SZ_IW > 0 ? M_SZ_IW : 1];
    casadi_real w[M_SZ_W > 0 ? M_SZ_W : 1];
} Instance;

typedef struct {
    unsigned long long magic;
    ModelData d;
} SavedState;

void core_log(Instance *c, CoreStatus status, unsigned category, const char *fmt, ...);
#define LOG_ERR(c, ...) core_log((c), CORE_ERROR, LOG_ERROR, __VA_ARGS__)
#define LOG_WARN(c, ...) core_log((c), CORE_WARNING, LOG_WARNING, __VA_ARGS__)
#define LOG_EVENT(c, ...) core_log((c), CORE_OK, LOG_EVENTS, __VA_ARGS__)

Phase core_phase(const Instance *c);
int core_check_phase(Instance *c, const char *fn, unsigned allowed_mask);
void core_set_start_values(Instance *c);
void core_invalidate(Instance *c);
/* Debug logging: n == 0 switches every category on or off; otherwise the named ones. */
CoreStatus core_set_debug_logging(Instance *c, int on, size_t n, const char *const categories[], const char *fn);
CoreStatus core_setup(Instance *c, double start, int stop_defined, double stop, const char *fn);
CoreStatus core_exit_initialization(Instance *c, const char *fn);

int core_is_state_vr(unsigned vr);
int core_is_der_vr(unsigned vr);
int core_is_input_vr(unsigned vr);
int core_is_output_vr(unsigned vr);
int core_is_param_vr(unsigned vr);
int core_is_known_vr(unsigned vr);

CoreStatus core_get_real(Instance *c, const unsigned vr[], size_t n, double value[], const char *fn);
CoreStatus core_set_real(Instance *c, const unsigned vr[], size_t n, const double value[], const char *fn);
CoreStatus core_do_step(Instance *c, double t, double dt, const char *fn);
CoreStatus core_derivatives(Instance *c, double out[], size_t nx, const char *fn);
CoreStatus core_set_states(Instance *c, const double x[], size_t nx, const char *fn);
CoreStatus core_directional(Instance *c, const unsigned unknowns[], size_t nu, const unsigned knowns[],
                            size_t nk, const double dv_known[], double dv_unknown[], const char *fn);
/* Serialization of a SavedState: magic, count, the doubles of ModelData (same-platform byte order). */
void core_serialize(const SavedState *s, unsigned char *out);
CoreStatus core_deserialize(Instance *c, const unsigned char *in, size_t size, SavedState *s, const char *fn);

#if defined(__GNUC__)
#pragma GCC visibility pop
#endif

#endif
