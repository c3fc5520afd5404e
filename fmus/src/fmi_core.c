/*
 * Model-independent core shared by the FMI 2.0 and 3.0 layers (see fmi_core.h). It holds the
 * instance state machine, value access by value reference with all-or-nothing checks, the
 * fixed-step co-simulation step and the derivatives and Jacobian of the generated model.
 *
 * Co-simulation step: hold u and take n = max(1, ceil(dt/substep - 1e-9)) sub-steps of h = dt/n
 * with model_step, the arithmetic of districtfr.models.twosite.plant.PythonPlant.step, so a Python plant
 * with the same step function agrees to round-off.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi_core.h"

#if defined(__GNUC__)
#pragma GCC visibility push(hidden)
#endif

const char *const CORE_LOG_CATEGORY_NAMES[CORE_N_LOG_CATEGORIES] = {"logEvents", "logStatusWarning",
                                                                    "logStatusError", "logAll"};

/* Errors are always reported; warnings and events only while debug logging is on for their
   category (or logAll): FMI 2.0 §2.1.5, FMI 3.0 §2.3.1. */
#define DEFAULT_LOG_MASK LOG_ERROR

void core_log(Instance *c, CoreStatus status, unsigned category, const char *fmt, ...) {
    char buf[1024];
    va_list ap;
    int idx = 0;
    if (c == NULL || c->logger == NULL) return;
    if (status < CORE_ERROR && !(c->logging_on && (c->log_mask & (category | LOG_ALL)))) return;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    while (category > 1u) { category >>= 1; ++idx; }
    c->logger(c, status, CORE_LOG_CATEGORY_NAMES[idx], buf);
}

Phase core_phase(const Instance *c) {
    int ph = (int)c->d.phase;
    return (ph >= 0 && ph <= (int)PHASE_ERROR) ? (Phase)ph : PHASE_ERROR;
}

int core_check_phase(Instance *c, const char *fn, unsigned allowed_mask) {
    if (c == NULL) return 0;
    if (!(allowed_mask & (1u << core_phase(c)))) {
        LOG_ERR(c, "%s: not allowed in the current state of the instance (phase %d)", fn, (int)core_phase(c));
        return 0;
    }
    return 1;
}

void core_invalidate(Instance *c) { c->outputs_valid = 0; c->xdot_valid = 0; }

void core_set_start_values(Instance *c) {
    int i;
    memset(&c->d, 0, sizeof c->d);
    for (i = 0; i < M_NX; ++i) c->d.x[i] = M_X_START[i];
    for (i = 0; i < M_NU; ++i) c->d.u[i] = M_U_START[i];
    for (i = 0; i < M_NP; ++i) c->d.p[i] = M_P_START[i];
    c->d.substep_s = M_DEFAULT_SUBSTEP_S;
    c->d.time = 0.0;
    c->d.phase = PHASE_INSTANTIATED;
    c->d.continuous_mode = 0.0;
    c->d.stop_time = INFINITY;
    core_invalidate(c);
}

CoreStatus core_set_debug_logging(Instance *c, int on, size_t n, const char *const categories[], const char *fn) {
    size_t i;
    int j;
    if (n == 0) {
        c->logging_on = on;
        c->log_mask = on ? (LOG_EVENTS | LOG_WARNING | LOG_ERROR | LOG_ALL) : DEFAULT_LOG_MASK;
        return CORE_OK;
    }
    for (i = 0; i < n; ++i) {
        int found = 0;
        for (j = 0; j < CORE_N_LOG_CATEGORIES; ++j) {
            if (categories[i] && strcmp(categories[i], CORE_LOG_CATEGORY_NAMES[j]) == 0) {
                if (on) c->log_mask |= (1u << j); else c->log_mask &= ~(1u << j);
                found = 1;
            }
        }
        if (!found) {
            LOG_ERR(c, "%s: unknown log category '%s'", fn, categories[i] ? categories[i] : "(null)");
            return CORE_ERROR;
        }
    }
    /* debug logging is on while any category besides the always-reported errors is */
    c->log_mask |= LOG_ERROR;
    c->logging_on = (c->log_mask & ~(unsigned)LOG_ERROR) != 0;
    return CORE_OK;
}

CoreStatus core_setup(Instance *c, double start, int stop_defined, double stop, const char *fn) {
    if (!isfinite(start)) { LOG_ERR(c, "%s: start time is not finite", fn); return CORE_ERROR; }
    if (stop_defined && !(stop >= start)) {  /* NaN fails too */
        LOG_ERR(c, "%s: stop time %g is before the start time %g", fn, stop, start);
        return CORE_ERROR;
    }
    c->d.time = start;
    c->d.stop_time = stop_defined ? stop : INFINITY;
    return CORE_OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Model evaluation                                                                                */

static int all_finite(const double *v, int n) {
    int i;
    for (i = 0; i < n; ++i) if (!isfinite(v[i])) return 0;
    return 1;
}

static void nonfinite_names(const double *v, int n, const char *const *names, char *out, size_t size) {
    int i;
    size_t used = 0;
    out[0] = '\0';
    for (i = 0; i < n && used + 1 < size; ++i) {
        if (!isfinite(v[i])) {
            int k = snprintf(out + used, size - used, "%s%s", used ? ", " : "", names[i]);
            if (k < 0) break;
            used += (size_t)k;
        }
    }
}

static int eval_outputs(Instance *c) {
    if (c->outputs_valid) return 0;
    c->arg[0] = c->d.x; c->arg[1] = c->d.u; c->arg[2] = c->d.p;
    c->res[0] = c->y;
    if (model_outputs(c->arg, c->res, c->iw, c->w, 0)) return 1;
    c->outputs_valid = 1;
    return 0;
}

static int eval_xdot(Instance *c) {
    if (c->xdot_valid) return 0;
    c->arg[0] = c->d.x; c->arg[1] = c->d.u; c->arg[2] = c->d.p;
    c->res[0] = c->xdot;
    if (model_rhs(c->arg, c->res, c->iw, c->w, 0)) return 1;
    c->xdot_valid = 1;
    return 0;
}

/* A parameter value acceptable to the model? NULL or the reason. */
static const char *parameter_problem(int i, double v, char *buf, size_t size) {
    if (!isfinite(v)) return "is not finite";
    if (M_P_LO_STRICT[i] ? !(v > M_P_LO[i]) : !(v >= M_P_LO[i])) {
        snprintf(buf, size, "must be %s %g", M_P_LO_STRICT[i] ? ">" : ">=", M_P_LO[i]);
        return buf;
    }
    if (M_P_HI_STRICT[i] ? !(v < M_P_HI[i]) : !(v <= M_P_HI[i])) {
        snprintf(buf, size, "must be %s %g", M_P_HI_STRICT[i] ? "<" : "<=", M_P_HI[i]);
        return buf;
    }
    return NULL;
}

/* ---------------------------------------------------------------------------------------------- */
/* Value references                                                                                */

#define IN_RANGE(vr, first, n) ((unsigned)((vr) - (first)) < (unsigned)(n))
int core_is_state_vr(unsigned vr) { return IN_RANGE(vr, M_VR_STATE0, M_NX); }
int core_is_der_vr(unsigned vr) { return IN_RANGE(vr, M_VR_DER0, M_NX); }
int core_is_input_vr(unsigned vr) { return IN_RANGE(vr, M_VR_U0, M_NU); }
int core_is_output_vr(unsigned vr) { return IN_RANGE(vr, M_VR_Y0, M_NY); }
int core_is_param_vr(unsigned vr) { return IN_RANGE(vr, M_VR_P0, M_NP); }
int core_is_known_vr(unsigned vr) {
    return core_is_state_vr(vr) || core_is_der_vr(vr) || core_is_input_vr(vr) || core_is_output_vr(vr)
        || core_is_param_vr(vr) || vr == M_VR_SUBSTEP;
}

CoreStatus core_exit_initialization(Instance *c, const char *fn) {
    char names[512];
    /* the start values of different states may have been set by different calls */
    if (!all_finite(c->d.x, M_NX)) {
        nonfinite_names(c->d.x, M_NX, M_STATE_NAMES, names, sizeof names);
        LOG_ERR(c, "%s: non-finite initial state: %s", fn, names);
        c->d.phase = PHASE_ERROR;
        return CORE_ERROR;
    }
    c->d.phase = PHASE_STEP;
    c->d.continuous_mode = 0.0;  /* ME: after initialization the FMU is in event mode */
    core_invalidate(c);
    return CORE_OK;
}

CoreStatus core_get_real(Instance *c, const unsigned vr[], size_t n, double value[], const char *fn) {
    size_t i;
    for (i = 0; i < n; ++i) {
        unsigned r = vr[i];
        if (core_is_state_vr(r)) {
            value[i] = c->d.x[r - M_VR_STATE0];
        } else if (core_is_der_vr(r)) {
            if (eval_xdot(c)) { LOG_ERR(c, "%s: evaluation of the derivatives failed", fn); return CORE_ERROR; }
            value[i] = c->xdot[r - M_VR_DER0];
        } else if (core_is_input_vr(r)) {
            value[i] = c->d.u[r - M_VR_U0];
        } else if (core_is_output_vr(r)) {
            if (eval_outputs(c)) { LOG_ERR(c, "%s: evaluation of the outputs failed", fn); return CORE_ERROR; }
            value[i] = c->y[r - M_VR_Y0];
        } else if (core_is_param_vr(r)) {
            value[i] = c->d.p[r - M_VR_P0];
        } else if (r == M_VR_SUBSTEP) {
            value[i] = c->d.substep_s;
        } else if (r == M_VR_TIME) {  /* FMI 3.0 declares time as a variable */
            value[i] = c->d.time;
        } else {
            LOG_ERR(c, "%s: unknown value reference %u", fn, r);
            return CORE_ERROR;
        }
    }
    return CORE_OK;
}

/* All or nothing: every value is checked in a first pass and only then are all applied, so a
   rejected value (e.g. a NaN input) leaves the instance exactly as it was. */
CoreStatus core_set_real(Instance *c, const unsigned vr[], size_t n, const double value[], const char *fn) {
    CoreStatus status = CORE_OK;
    size_t i;
    int before_init, me_continuous, pass;
    char why_buf[64];
    before_init = core_phase(c) != PHASE_STEP;
    me_continuous = c->kind == CORE_ME && c->d.continuous_mode != 0.0 && !before_init;
    for (pass = 0; pass < 2; ++pass) {
        const int apply = pass == 1;
        for (i = 0; i < n; ++i) {
            unsigned r = vr[i];
            double v = value[i];
            if (core_is_input_vr(r)) {
                int k = (int)(r - M_VR_U0);
                if (!isfinite(v)) {
                    /* rejected: a NaN input would silently turn the whole trajectory into NaN */
                    LOG_ERR(c, "%s: input %s = %g is not finite; value rejected", fn, M_INPUT_NAMES[k], v);
                    return CORE_ERROR;
                }
                if (apply) {
                    if (v < M_U_MIN[k] || v > M_U_MAX[k]) {
                        LOG_WARN(c, "%s: input %s = %.17g outside its declared range [%g, %g]; applied anyway",
                                 fn, M_INPUT_NAMES[k], v, M_U_MIN[k], M_U_MAX[k]);
                        status = CORE_WARNING;
                    }
                    c->d.u[k] = v;
                }
            } else if (core_is_state_vr(r)) {
                int k = (int)(r - M_VR_STATE0);
                /* FMI 2.0.1 / 3.0: in model exchange a continuous state may be set after
                   initialization as through set-continuous-states; in co-simulation only inputs
                   and tunable parameters change between steps */
                if (!before_init && c->kind != CORE_ME) {
                    LOG_ERR(c, "%s: state %s can be set only before initialization ends in "
                               "co-simulation (restore an FMU state instead)", fn, M_STATE_NAMES[k]);
                    return CORE_ERROR;
                }
                if (!isfinite(v)) {
                    LOG_ERR(c, "%s: value of state %s = %g is not finite", fn, M_STATE_NAMES[k], v);
                    return CORE_ERROR;
                }
                if (apply) c->d.x[k] = v;
            } else if (core_is_param_vr(r)) {
                int k = (int)(r - M_VR_P0);
                const char *why = parameter_problem(k, v, why_buf, sizeof why_buf);
                if (!before_init && !M_P_TUNABLE[k]) {
                    LOG_ERR(c, "%s: parameter %s is fixed; set it before initialization ends", fn, M_P_NAMES[k]);
                    return CORE_ERROR;
                }
                if (me_continuous) {
                    LOG_ERR(c, "%s: tunable parameter %s can change only in event mode", fn, M_P_NAMES[k]);
                    return CORE_ERROR;
                }
                if (why) {
                    LOG_ERR(c, "%s: parameter %s = %g %s; value rejected", fn, M_P_NAMES[k], v, why);
                    return CORE_ERROR;
                }
                if (apply) c->d.p[k] = v;
            } else if (r == M_VR_SUBSTEP) {
                if (!(isfinite(v) && v > 0.0)) {
                    LOG_ERR(c, "%s: substep_s = %g must be a positive number of seconds", fn, v);
                    return CORE_ERROR;
                }
                if (apply) c->d.substep_s = v;
            } else if (r == M_VR_TIME) {
                LOG_ERR(c, "%s: time is the independent variable; it cannot be set", fn);
                return CORE_ERROR;
            } else if (core_is_der_vr(r) || core_is_output_vr(r)) {
                LOG_ERR(c, "%s: value reference %u is a calculated variable and cannot be set", fn, r);
                return CORE_ERROR;
            } else {
                LOG_ERR(c, "%s: unknown value reference %u", fn, r);
                return CORE_ERROR;
            }
        }
    }
    core_invalidate(c);
    return status;
}

/* ---------------------------------------------------------------------------------------------- */
/* Co-simulation step, derivatives, Jacobian                                                       */

CoreStatus core_do_step(Instance *c, double t, double dt, const char *fn) {
    double x[M_NX], xn[M_NX], h;
    long n, k;
    char names[512];
    if (!(isfinite(dt) && dt > 0.0) || !isfinite(t)) {
        LOG_ERR(c, "%s: communication step size %g must be a positive number of seconds", fn, dt);
        return CORE_ERROR;
    }
    /* FMI 2.0 §4.2.2 / FMI 3.0 §4.2.1: a step ending after the stop time is an error (tolerance:
       a few ulps of the end point, so t_stop reached as t0 + k·dt is accepted) */
    if (t + dt > c->d.stop_time + 1e-12 * fmax(1.0, fabs(c->d.stop_time))) {
        LOG_ERR(c, "%s: the step from t=%.17g s by %g s ends after the stop time %.17g s", fn, t, dt, c->d.stop_time);
        c->d.phase = PHASE_ERROR;
        return CORE_ERROR;
    }
    if (!all_finite(c->d.u, M_NU)) {  /* cannot happen through set-real; guards restored states */
        LOG_ERR(c, "%s: non-finite input", fn);
        return CORE_ERROR;
    }
    {
        /* the sub-step count, with its bound checked as a double: a huge count would overflow
           the integer conversion */
        double nd = ceil(dt / c->d.substep_s - 1e-9);
        if (!(nd <= M_MAX_SUBSTEPS)) {
            LOG_ERR(c, "%s: substep_s = %g s would take %.3g sub-steps for a step of %g s "
                    "(at most %.0f); use a larger sub-step", fn, c->d.substep_s, nd, dt, M_MAX_SUBSTEPS);
            return CORE_ERROR;
        }
        n = nd < 1.0 ? 1 : (long)nd;
    }
    h = dt / (double)n;
    memcpy(x, c->d.x, sizeof x);
    c->arg[1] = c->d.u; c->arg[2] = c->d.p; c->arg[3] = &h;
    c->res[0] = xn;
    for (k = 0; k < n; ++k) {
        c->arg[0] = x;
        if (model_step(c->arg, c->res, c->iw, c->w, 0)) {
            LOG_ERR(c, "%s: evaluation of the integrator step failed", fn);
            c->d.phase = PHASE_ERROR;
            return CORE_ERROR;
        }
        memcpy(x, xn, sizeof x);
    }
    if (!all_finite(x, M_NX)) {
        /* keep the last good state, so the host can inspect it or restore a snapshot */
        nonfinite_names(x, M_NX, M_STATE_NAMES, names, sizeof names);
        LOG_ERR(c, "%s: state turned non-finite in the step from t=%.17g s by %g s: %s", fn, t, dt, names);
        c->d.phase = PHASE_ERROR;
        return CORE_ERROR;
    }
    memcpy(c->d.x, x, sizeof x);
    c->d.time = t + dt;  /* from the host's communication point, not a running sum */
    core_invalidate(c);
    return CORE_OK;
}

CoreStatus core_derivatives(Instance *c, double out[], size_t nx, const char *fn) {
    char names[512];
    if (nx != M_NX) { LOG_ERR(c, "%s: nx=%u, expected %d", fn, (unsigned)nx, M_NX); return CORE_ERROR; }
    if (eval_xdot(c)) { LOG_ERR(c, "%s: evaluation failed", fn); return CORE_ERROR; }
    if (!all_finite(c->xdot, M_NX)) {
        nonfinite_names(c->xdot, M_NX, M_DER_NAMES, names, sizeof names);
        LOG_ERR(c, "%s: non-finite derivative at t=%.17g s: %s", fn, c->d.time, names);
        return CORE_ERROR;
    }
    if (M_NX > 0) memcpy(out, c->xdot, sizeof(double) * M_NX);
    return CORE_OK;
}

CoreStatus core_set_states(Instance *c, const double x[], size_t nx, const char *fn) {
    char names[512];
    if (nx != M_NX) { LOG_ERR(c, "%s: nx=%u, expected %d", fn, (unsigned)nx, M_NX); return CORE_ERROR; }
    if (!all_finite(x, M_NX)) {
        nonfinite_names(x, M_NX, M_STATE_NAMES, names, sizeof names);
        LOG_ERR(c, "%s: non-finite state at t=%.17g s: %s", fn, c->d.time, names);
        return CORE_ERROR;
    }
    if (M_NX > 0) memcpy(c->d.x, x, sizeof(double) * M_NX);
    core_invalidate(c);
    return CORE_OK;
}

/* Row of the Jacobian for an unknown (states are handled as identity), column for a known. */
static int jac_row(unsigned r) {
    if (core_is_der_vr(r)) return (int)(r - M_VR_DER0);
    if (core_is_output_vr(r)) return M_NX + (int)(r - M_VR_Y0);
    return -1;
}
static int jac_col(unsigned r) {
    if (core_is_state_vr(r)) return (int)(r - M_VR_STATE0);
    if (core_is_input_vr(r)) return M_NX + (int)(r - M_VR_U0);
    return -1;
}

CoreStatus core_directional(Instance *c, const unsigned unknowns[], size_t nu, const unsigned knowns[],
                            size_t nk, const double dv_known[], double dv_unknown[], const char *fn) {
    double jac[M_JAC_ROWS * M_JAC_COLS]; /* column-major, as CasADi stores dense matrices */
    size_t i, j;
    for (j = 0; j < nk; ++j) {
        if (jac_col(knowns[j]) < 0) {
            LOG_ERR(c, "%s: value reference %u is not a state or an input", fn, knowns[j]);
            return CORE_ERROR;
        }
    }
    c->arg[0] = c->d.x; c->arg[1] = c->d.u; c->arg[2] = c->d.p;
    c->res[0] = jac;
    if (model_jac(c->arg, c->res, c->iw, c->w, 0)) { LOG_ERR(c, "%s: Jacobian evaluation failed", fn); return CORE_ERROR; }
    for (i = 0; i < nu; ++i) {
        int row = jac_row(unknowns[i]);
        double acc = 0.0;
        if (row < 0 && !core_is_state_vr(unknowns[i])) {
            LOG_ERR(c, "%s: value reference %u is not a derivative, output or state", fn, unknowns[i]);
            return CORE_ERROR;
        }
        for (j = 0; j < nk; ++j) {
            int col = jac_col(knowns[j]);
            if (row >= 0) acc += jac[(size_t)col * M_JAC_ROWS + (size_t)row] * dv_known[j];
            else if (knowns[j] == unknowns[i]) acc += dv_known[j];  /* d x_i / d x_i = 1 */
        }
        dv_unknown[i] = acc;
    }
    return CORE_OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Serialized FMU state                                                                            */

void core_serialize(const SavedState *s, unsigned char *out) {
    unsigned long long header[2];
    header[0] = CORE_STATE_MAGIC;
    header[1] = (unsigned long long)CORE_N_DATA_DOUBLES;
    memcpy(out, header, sizeof header);
    memcpy(out + sizeof header, &s->d, sizeof(ModelData));
}

CoreStatus core_deserialize(Instance *c, const unsigned char *in, size_t size, SavedState *s, const char *fn) {
    unsigned long long header[2];
    ModelData d;
    const char *why;
    char why_buf[64];
    int i;
    if (size != CORE_SERIALIZED_SIZE) {
        LOG_ERR(c, "%s: %u bytes, expected %u", fn, (unsigned)size, (unsigned)CORE_SERIALIZED_SIZE);
        return CORE_ERROR;
    }
    memcpy(header, in, sizeof header);
    if (header[0] != CORE_STATE_MAGIC || header[1] != (unsigned long long)CORE_N_DATA_DOUBLES) {
        LOG_ERR(c, "%s: not a serialized state of this FMU version", fn);
        return CORE_ERROR;
    }
    /* a blob from elsewhere: check what the instance will trust before accepting it */
    memcpy(&d, in + sizeof header, sizeof d);
    if (!(d.phase >= 0.0 && d.phase <= (double)PHASE_ERROR && d.phase == floor(d.phase))) {
        LOG_ERR(c, "%s: invalid phase %g", fn, d.phase);
        return CORE_ERROR;
    }
    if (!(isfinite(d.substep_s) && d.substep_s > 0.0) || !isfinite(d.time) || isnan(d.stop_time)
        || !all_finite(d.x, M_NX) || !all_finite(d.u, M_NU)) {
        LOG_ERR(c, "%s: non-finite time, sub-step, state or input", fn);
        return CORE_ERROR;
    }
    for (i = 0; i < M_NP; ++i) {
        why = parameter_problem(i, d.p[i], why_buf, sizeof why_buf);
        if (why) {
            LOG_ERR(c, "%s: parameter %s = %g %s", fn, M_P_NAMES[i], d.p[i], why);
            return CORE_ERROR;
        }
    }
    s->magic = CORE_STATE_MAGIC;
    s->d = d;
    return CORE_OK;
}

#if defined(__GNUC__)
#pragma GCC visibility pop
#endif
