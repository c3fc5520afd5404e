/*
 * FMI 2.0 layer (Co-Simulation and Model Exchange in one binary) over the model-independent core
 * (fmi_core.c) and a generated model (model_config.h, model_functions.c). Nothing here knows the
 * model: sizes, names and value references come from model_config.h.
 *
 * State machine (FMI 2.0 §4.2.4, §3.2.3): instantiated → initialization mode → step complete (CS)
 * or event / continuous-time mode (ME) → terminated; error after an fmi2Error. The masks passed
 * to core_check_phase name the states each function is allowed in.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmi_core.h"

typedef struct {
    fmi2CallbackFunctions cb;
} Layer2;

static fmi2Status st(CoreStatus s) { return (fmi2Status)s; }  /* same numbering in FMI 2.0 */

static void logger2(Instance *c, CoreStatus status, const char *category, const char *message) {
    Layer2 *l = (Layer2 *)c->layer;
    if (l == NULL || l->cb.logger == NULL) return;
    /* the logger's message is itself a printf format: pass ours through "%s" */
    l->cb.logger(l->cb.componentEnvironment, c->instance_name, (fmi2Status)status, category, "%s", message);
}

#define INST(fn, mask)                                                     \
    Instance *c = (Instance *)comp;                                        \
    if (!core_check_phase(c, fn, (mask))) return fmi2Error

/* ---------------------------------------------------------------------------------------------- */
/* Common functions                                                                                */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component comp, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    INST("fmi2SetDebugLogging", M_ANY);
    return st(core_set_debug_logging(c, loggingOn ? 1 : 0, nCategories, categories, "fmi2SetDebugLogging"));
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *c;
    Layer2 *l;
    size_t len;
    (void)fmuResourceLocation; (void)visible;
    if (functions == NULL || functions->allocateMemory == NULL || functions->freeMemory == NULL) return NULL;
    if (instanceName == NULL || instanceName[0] == '\0') {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, "?", fmi2Error, "logStatusError",
                              "fmi2Instantiate: missing instance name");
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, M_TOKEN) != 0) {
        if (functions->logger)
            functions->logger(functions->componentEnvironment, instanceName, fmi2Error, "logStatusError",
                              "fmi2Instantiate: GUID %s does not match this binary (%s): rebuild the FMU",
                              fmuGUID ? fmuGUID : "(null)", M_TOKEN);
        return NULL;
    }
    if (fmuType != fmi2CoSimulation && fmuType != fmi2ModelExchange) return NULL;
    c = (Instance *)functions->allocateMemory(1, sizeof(Instance));
    if (c == NULL) return NULL;
    l = (Layer2 *)functions->allocateMemory(1, sizeof(Layer2));
    len = strlen(instanceName) + 1;
    c->instance_name = (char *)functions->allocateMemory(len, 1);
    if (l == NULL || c->instance_name == NULL) {
        if (l) functions->freeMemory(l);
        if (c->instance_name) functions->freeMemory(c->instance_name);
        functions->freeMemory(c);
        return NULL;
    }
    memcpy(c->instance_name, instanceName, len);
    l->cb = *functions;
    c->layer = l;
    c->logger = logger2;
    c->kind = fmuType == fmi2CoSimulation ? CORE_CS : CORE_ME;
    core_set_debug_logging(c, loggingOn ? 1 : 0, 0, NULL, "fmi2Instantiate");
    core_set_start_values(c);
    LOG_EVENT(c, "instantiated (%s)", fmuType == fmi2CoSimulation ? "co-simulation" : "model exchange");
    return c;
}

void fmi2FreeInstance(fmi2Component comp) {
    Instance *c = (Instance *)comp;
    fmi2CallbackFreeMemory free_memory;
    if (c == NULL) return;
    free_memory = ((Layer2 *)c->layer)->cb.freeMemory;
    free_memory(c->instance_name);
    free_memory(c->layer);
    free_memory(c);
}

fmi2Status fmi2SetupExperiment(fmi2Component comp, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    INST("fmi2SetupExperiment", M_INST);
    (void)toleranceDefined; (void)tolerance;
    return st(core_setup(c, startTime, stopTimeDefined ? 1 : 0, stopTime, "fmi2SetupExperiment"));
}

fmi2Status fmi2EnterInitializationMode(fmi2Component comp) {
    INST("fmi2EnterInitializationMode", M_INST);
    c->d.phase = PHASE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component comp) {
    INST("fmi2ExitInitializationMode", M_INIT);
    return st(core_exit_initialization(c, "fmi2ExitInitializationMode"));
}

fmi2Status fmi2Terminate(fmi2Component comp) {
    INST("fmi2Terminate", M_STEP | M_ERR);
    c->d.phase = PHASE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component comp) {
    INST("fmi2Reset", M_ANY);
    core_set_start_values(c);
    return fmi2OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Getting and setting values                                                                      */

fmi2Status fmi2GetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    INST("fmi2GetReal", M_ANY);
    return st(core_get_real(c, vr, nvr, value, "fmi2GetReal"));
}

fmi2Status fmi2SetReal(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    INST("fmi2SetReal", M_INST | M_INIT | M_STEP);
    return st(core_set_real(c, vr, nvr, value, "fmi2SetReal"));
}

/* The generated models have no Integer, Boolean or String variables: only empty requests succeed. */
#define NO_VARIABLES_OF_TYPE(fn)                                                            \
    INST(fn, M_ANY);                                                                        \
    (void)value;                                                                            \
    if (nvr > 0) { LOG_ERR(c, fn ": unknown value reference %u", (unsigned)vr[0]); return fmi2Error; } \
    return fmi2OK;

fmi2Status fmi2GetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) { NO_VARIABLES_OF_TYPE("fmi2GetInteger") }
fmi2Status fmi2GetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) { NO_VARIABLES_OF_TYPE("fmi2GetBoolean") }
fmi2Status fmi2GetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) { NO_VARIABLES_OF_TYPE("fmi2GetString") }
fmi2Status fmi2SetInteger(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) { NO_VARIABLES_OF_TYPE("fmi2SetInteger") }
fmi2Status fmi2SetBoolean(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) { NO_VARIABLES_OF_TYPE("fmi2SetBoolean") }
fmi2Status fmi2SetString(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) { NO_VARIABLES_OF_TYPE("fmi2SetString") }

/* ---------------------------------------------------------------------------------------------- */
/* FMU state: get, set, free, serialize                                                            */

fmi2Status fmi2GetFMUstate(fmi2Component comp, fmi2FMUstate *state) {
    SavedState *s;
    INST("fmi2GetFMUstate", M_ANY);
    if (state == NULL) return fmi2Error;
    s = (SavedState *)*state;
    if (s == NULL) {  /* a non-NULL *state is a previous snapshot to overwrite (FMI 2.0 §2.1.8) */
        s = (SavedState *)((Layer2 *)c->layer)->cb.allocateMemory(1, sizeof(SavedState));
        if (s == NULL) { LOG_ERR(c, "fmi2GetFMUstate: out of memory"); return fmi2Error; }
    }
    s->magic = CORE_STATE_MAGIC;
    s->d = c->d;
    *state = s;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component comp, fmi2FMUstate state) {
    const SavedState *s = (const SavedState *)state;
    INST("fmi2SetFMUstate", M_ANY);
    if (s == NULL || s->magic != CORE_STATE_MAGIC) {
        LOG_ERR(c, "fmi2SetFMUstate: not a state of this FMU");
        return fmi2Error;
    }
    c->d = s->d;
    core_invalidate(c);
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component comp, fmi2FMUstate *state) {
    INST("fmi2FreeFMUstate", M_ANY);
    if (state == NULL || *state == NULL) return fmi2OK;
    ((Layer2 *)c->layer)->cb.freeMemory(*state);
    *state = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component comp, fmi2FMUstate state, size_t *size) {
    INST("fmi2SerializedFMUstateSize", M_ANY);
    (void)state;
    *size = CORE_SERIALIZED_SIZE;
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component comp, fmi2FMUstate state, fmi2Byte serializedState[], size_t size) {
    const SavedState *s = (const SavedState *)state;
    INST("fmi2SerializeFMUstate", M_ANY);
    if (s == NULL || s->magic != CORE_STATE_MAGIC) { LOG_ERR(c, "fmi2SerializeFMUstate: not a state of this FMU"); return fmi2Error; }
    if (size < CORE_SERIALIZED_SIZE) {
        LOG_ERR(c, "fmi2SerializeFMUstate: buffer of %u bytes is too small (need %u)", (unsigned)size, (unsigned)CORE_SERIALIZED_SIZE);
        return fmi2Error;
    }
    core_serialize(s, (unsigned char *)serializedState);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component comp, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *state) {
    SavedState tmp, *s;
    INST("fmi2DeSerializeFMUstate", M_ANY);
    if (core_deserialize(c, (const unsigned char *)serializedState, size, &tmp, "fmi2DeSerializeFMUstate") != CORE_OK)
        return fmi2Error;
    s = (SavedState *)*state;
    if (s == NULL) {
        s = (SavedState *)((Layer2 *)c->layer)->cb.allocateMemory(1, sizeof(SavedState));
        if (s == NULL) { LOG_ERR(c, "fmi2DeSerializeFMUstate: out of memory"); return fmi2Error; }
    }
    *s = tmp;
    *state = s;
    return fmi2OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Directional derivatives: d(der(x), y)/d(x, u) from the generated Jacobian                       */

fmi2Status fmi2GetDirectionalDerivative(fmi2Component comp, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    INST("fmi2GetDirectionalDerivative", M_INIT | M_STEP | M_TERM | M_ERR);
    return st(core_directional(c, vUnknown_ref, nUnknown, vKnown_ref, nKnown, dvKnown, dvUnknown,
                               "fmi2GetDirectionalDerivative"));
}

/* ---------------------------------------------------------------------------------------------- */
/* Co-Simulation                                                                                   */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    INST("fmi2SetRealInputDerivatives", M_ANY);
    (void)vr; (void)order; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR(c, "fmi2SetRealInputDerivatives: inputs are held constant over a step (canInterpolateInputs=false)");
    return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component comp, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    INST("fmi2GetRealOutputDerivatives", M_ANY);
    (void)vr; (void)order; (void)value;
    if (nvr == 0) return fmi2OK;
    LOG_ERR(c, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder=0)");
    return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component comp, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    INST("fmi2DoStep", M_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (c->kind != CORE_CS) { LOG_ERR(c, "fmi2DoStep: instance was created for model exchange"); return fmi2Error; }
    return st(core_do_step(c, currentCommunicationPoint, communicationStepSize, "fmi2DoStep"));
}

fmi2Status fmi2CancelStep(fmi2Component comp) {
    INST("fmi2CancelStep", M_ANY);
    LOG_ERR(c, "fmi2CancelStep: fmi2DoStep never returns fmi2Pending");
    return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Status *value) {
    INST("fmi2GetStatus", M_ANY);
    if (s == fmi2DoStepStatus) { *value = fmi2OK; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetRealStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Real *value) {
    INST("fmi2GetRealStatus", M_ANY);
    if (s == fmi2LastSuccessfulTime) { *value = c->d.time; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Integer *value) {
    INST("fmi2GetIntegerStatus", M_ANY);
    (void)s; (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component comp, const fmi2StatusKind s, fmi2Boolean *value) {
    INST("fmi2GetBooleanStatus", M_ANY);
    if (s == fmi2Terminated) { *value = fmi2False; return fmi2OK; }
    return fmi2Discard;
}

fmi2Status fmi2GetStringStatus(fmi2Component comp, const fmi2StatusKind s, fmi2String *value) {
    INST("fmi2GetStringStatus", M_ANY);
    (void)s; (void)value;
    return fmi2Discard;
}

/* ---------------------------------------------------------------------------------------------- */
/* Model Exchange                                                                                  */

#define INST_ME(fn, mask)                                                                           \
    INST(fn, mask);                                                                                 \
    if (c->kind != CORE_ME) { LOG_ERR(c, fn ": instance was created for co-simulation"); return fmi2Error; }

fmi2Status fmi2EnterEventMode(fmi2Component comp) {
    INST_ME("fmi2EnterEventMode", M_STEP);
    c->d.continuous_mode = 0.0;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component comp, fmi2EventInfo *info) {
    INST_ME("fmi2NewDiscreteStates", M_STEP);
    /* no discrete states, no time or state events: one iteration and nothing changes */
    info->newDiscreteStatesNeeded = fmi2False;
    info->terminateSimulation = fmi2False;
    info->nominalsOfContinuousStatesChanged = fmi2False;
    info->valuesOfContinuousStatesChanged = fmi2False;
    info->nextEventTimeDefined = fmi2False;
    info->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component comp) {
    INST_ME("fmi2EnterContinuousTimeMode", M_STEP);
    c->d.continuous_mode = 1.0;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component comp, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    INST_ME("fmi2CompletedIntegratorStep", M_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component comp, fmi2Real time) {
    INST_ME("fmi2SetTime", M_INST | M_INIT | M_STEP);
    if (!isfinite(time)) { LOG_ERR(c, "fmi2SetTime: time is not finite"); return fmi2Error; }
    c->d.time = time;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component comp, const fmi2Real x[], size_t nx) {
    INST_ME("fmi2SetContinuousStates", M_STEP);
    return st(core_set_states(c, x, nx, "fmi2SetContinuousStates"));
}

fmi2Status fmi2GetDerivatives(fmi2Component comp, fmi2Real derivatives[], size_t nx) {
    INST_ME("fmi2GetDerivatives", M_INIT | M_STEP | M_TERM | M_ERR);
    return st(core_derivatives(c, derivatives, nx, "fmi2GetDerivatives"));
}

fmi2Status fmi2GetEventIndicators(fmi2Component comp, fmi2Real eventIndicators[], size_t ni) {
    INST_ME("fmi2GetEventIndicators", M_INIT | M_STEP | M_TERM | M_ERR);
    (void)eventIndicators;
    if (ni != 0) { LOG_ERR(c, "fmi2GetEventIndicators: the model has no event indicators (ni=%u)", (unsigned)ni); return fmi2Error; }
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component comp, fmi2Real x[], size_t nx) {
    INST_ME("fmi2GetContinuousStates", M_INIT | M_STEP | M_TERM | M_ERR);
    if (nx != M_NX) { LOG_ERR(c, "fmi2GetContinuousStates: nx=%u, expected %d", (unsigned)nx, M_NX); return fmi2Error; }
    memcpy(x, c->d.x, sizeof(double) * M_NX);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component comp, fmi2Real x_nominal[], size_t nx) {
    int i;
    INST_ME("fmi2GetNominalsOfContinuousStates", M_ANY);
    if (nx != M_NX) { LOG_ERR(c, "fmi2GetNominalsOfContinuousStates: nx=%u, expected %d", (unsigned)nx, M_NX); return fmi2Error; }
    for (i = 0; i < M_NX; ++i) x_nominal[i] = M_X_NOMINAL[i];
    return fmi2OK;
}
