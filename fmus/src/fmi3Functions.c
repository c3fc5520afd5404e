/*
 * FMI 3.0 layer (Co-Simulation and Model Exchange in one binary) over the model-independent core
 * (fmi_core.c) and a generated model (model_config.h, model_functions.c), the same core the FMI 2.0
 * layer uses. Nothing here knows the model.
 *
 * State machine (FMI 3.0 §4.2, §3.2): instantiated → initialization mode (entered with the
 * experiment's start and stop time) → step mode (CS) or event / continuous-time mode (ME) →
 * terminated; error after an fmi3Error. The model has Float64 variables only (time, states,
 * derivatives, inputs, outputs, parameters), no clocks, no event indicators, no discrete states.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmi_core.h"

typedef struct {
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
} Layer3;

static fmi3Status st(CoreStatus s) { return (fmi3Status)s; }  /* same numbering in FMI 3.0 */

static void logger3(Instance *c, CoreStatus status, const char *category, const char *message) {
    Layer3 *l = (Layer3 *)c->layer;
    if (l == NULL || l->log == NULL) return;
    l->log(l->env, (fmi3Status)status, category, message);
}

#define INST(fn, mask)                                                     \
    Instance *c = (Instance *)instance;                                    \
    if (!core_check_phase(c, fn, (mask))) return fmi3Error

/* ---------------------------------------------------------------------------------------------- */
/* Inquire version, logging, instantiation                                                         */

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    INST("fmi3SetDebugLogging", M_ANY);
    return st(core_set_debug_logging(c, loggingOn ? 1 : 0, nCategories, categories, "fmi3SetDebugLogging"));
}

static Instance *instantiate(fmi3String name, fmi3String token, CoreKind kind, fmi3Boolean loggingOn,
                             fmi3InstanceEnvironment env, fmi3LogMessageCallback log, const char *fn) {
    Instance *c;
    Layer3 *l;
    size_t len;
    if (name == NULL || name[0] == '\0') {
        if (log) log(env, fmi3Error, "logStatusError", "fmi3Instantiate: missing instance name");
        return NULL;
    }
    if (token == NULL || strcmp(token, M_TOKEN) != 0) {
        if (log) {
            char buf[256];
            snprintf(buf, sizeof buf, "%s: instantiation token %s does not match this binary (%s): "
                     "rebuild the FMU", fn, token ? token : "(null)", M_TOKEN);
            log(env, fmi3Error, "logStatusError", buf);
        }
        return NULL;
    }
    c = (Instance *)calloc(1, sizeof(Instance));
    l = (Layer3 *)calloc(1, sizeof(Layer3));
    len = strlen(name) + 1;
    if (c == NULL || l == NULL || (c->instance_name = (char *)malloc(len)) == NULL) {
        free(l);
        free(c);
        return NULL;
    }
    memcpy(c->instance_name, name, len);
    l->env = env;
    l->log = log;
    c->layer = l;
    c->logger = logger3;
    c->kind = kind;
    core_set_debug_logging(c, loggingOn ? 1 : 0, 0, NULL, fn);
    core_set_start_values(c);
    LOG_EVENT(c, "instantiated (%s)", kind == CORE_CS ? "co-simulation" : "model exchange");
    return c;
}

fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)resourcePath; (void)visible;
    return instantiate(instanceName, instantiationToken, CORE_ME, loggingOn, instanceEnvironment, logMessage,
                       "fmi3InstantiateModelExchange");
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)resourcePath; (void)visible; (void)earlyReturnAllowed; (void)requiredIntermediateVariables;
    (void)intermediateUpdate;
    if (eventModeUsed || nRequiredIntermediateVariables > 0) {
        /* hasEventMode and providesIntermediateUpdate are false in the model description */
        if (logMessage)
            logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                       "fmi3InstantiateCoSimulation: event mode and intermediate variables are not supported");
        return NULL;
    }
    return instantiate(instanceName, instantiationToken, CORE_CS, loggingOn, instanceEnvironment, logMessage,
                       "fmi3InstantiateCoSimulation");
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage,
                                               fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instanceName; (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    if (logMessage)
        logMessage(instanceEnvironment, fmi3Error, "logStatusError",
                   "fmi3InstantiateScheduledExecution: the FMU does not support scheduled execution");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *c = (Instance *)instance;
    if (c == NULL) return;
    free(c->instance_name);
    free(c->layer);
    free(c);
}

/* ---------------------------------------------------------------------------------------------- */
/* Initialization, termination, reset                                                              */

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    INST("fmi3EnterInitializationMode", M_INST);
    (void)toleranceDefined; (void)tolerance;
    if (core_setup(c, startTime, stopTimeDefined ? 1 : 0, stopTime, "fmi3EnterInitializationMode") != CORE_OK)
        return fmi3Error;
    c->d.phase = PHASE_INITIALIZATION;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    INST("fmi3ExitInitializationMode", M_INIT);
    return st(core_exit_initialization(c, "fmi3ExitInitializationMode"));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    INST("fmi3EnterEventMode", M_STEP);
    if (c->kind != CORE_ME) { LOG_ERR(c, "fmi3EnterEventMode: the co-simulation instance has no event mode"); return fmi3Error; }
    c->d.continuous_mode = 0.0;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    INST("fmi3Terminate", M_STEP | M_ERR);
    c->d.phase = PHASE_TERMINATED;
    return fmi3OK;
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    INST("fmi3Reset", M_ANY);
    core_set_start_values(c);
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Getting and setting values: Float64 only                                                        */

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    INST("fmi3GetFloat64", M_ANY);
    if (nValues != nValueReferences) {
        LOG_ERR(c, "fmi3GetFloat64: %u values for %u scalar variables", (unsigned)nValues, (unsigned)nValueReferences);
        return fmi3Error;
    }
    return st(core_get_real(c, valueReferences, nValueReferences, values, "fmi3GetFloat64"));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    INST("fmi3SetFloat64", M_INST | M_INIT | M_STEP);
    if (nValues != nValueReferences) {
        LOG_ERR(c, "fmi3SetFloat64: %u values for %u scalar variables", (unsigned)nValues, (unsigned)nValueReferences);
        return fmi3Error;
    }
    return st(core_set_real(c, valueReferences, nValueReferences, values, "fmi3SetFloat64"));
}

/* Every other type: the model has no such variables, so only empty requests succeed. */
#define NO_VARS(fn)                                                                                   \
    INST(fn, M_ANY);                                                                                  \
    if (nValueReferences > 0) {                                                                       \
        LOG_ERR(c, fn ": unknown value reference %u", (unsigned)valueReferences[0]);                  \
        return fmi3Error;                                                                             \
    }                                                                                                 \
    return fmi3OK;

#define GETTER(T, name)                                                                               \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference valueReferences[],               \
                    size_t nValueReferences, T values[], size_t nValues) {                            \
        (void)values; (void)nValues; NO_VARS(#name) }
#define SETTER(T, name)                                                                               \
    fmi3Status name(fmi3Instance instance, const fmi3ValueReference valueReferences[],               \
                    size_t nValueReferences, const T values[], size_t nValues) {                      \
        (void)values; (void)nValues; NO_VARS(#name) }

GETTER(fmi3Float32, fmi3GetFloat32)
GETTER(fmi3Int8, fmi3GetInt8)
GETTER(fmi3UInt8, fmi3GetUInt8)
GETTER(fmi3Int16, fmi3GetInt16)
GETTER(fmi3UInt16, fmi3GetUInt16)
GETTER(fmi3Int32, fmi3GetInt32)
GETTER(fmi3UInt32, fmi3GetUInt32)
GETTER(fmi3Int64, fmi3GetInt64)
GETTER(fmi3UInt64, fmi3GetUInt64)
GETTER(fmi3Boolean, fmi3GetBoolean)
GETTER(fmi3String, fmi3GetString)
SETTER(fmi3Float32, fmi3SetFloat32)
SETTER(fmi3Int8, fmi3SetInt8)
SETTER(fmi3UInt8, fmi3SetUInt8)
SETTER(fmi3Int16, fmi3SetInt16)
SETTER(fmi3UInt16, fmi3SetUInt16)
SETTER(fmi3Int32, fmi3SetInt32)
SETTER(fmi3UInt32, fmi3SetUInt32)
SETTER(fmi3Int64, fmi3SetInt64)
SETTER(fmi3UInt64, fmi3SetUInt64)
SETTER(fmi3Boolean, fmi3SetBoolean)
SETTER(fmi3String, fmi3SetString)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    NO_VARS("fmi3GetBinary")
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes; (void)values; (void)nValues;
    NO_VARS("fmi3SetBinary")
}

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)values;
    NO_VARS("fmi3GetClock")
}

fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)values;
    NO_VARS("fmi3SetClock")
}

/* ---------------------------------------------------------------------------------------------- */
/* Variable dependencies: not provided (providesPerElementDependencies = false)                    */

fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    INST("fmi3GetNumberOfVariableDependencies", M_ANY);
    (void)valueReference; (void)nDependencies;
    LOG_ERR(c, "fmi3GetNumberOfVariableDependencies: not provided; see <ModelStructure>");
    return fmi3Error;
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    INST("fmi3GetVariableDependencies", M_ANY);
    (void)dependent; (void)elementIndicesOfDependent; (void)independents; (void)elementIndicesOfIndependents;
    (void)dependencyKinds; (void)nDependencies;
    LOG_ERR(c, "fmi3GetVariableDependencies: not provided; see <ModelStructure>");
    return fmi3Error;
}

/* ---------------------------------------------------------------------------------------------- */
/* FMU state                                                                                       */

fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    SavedState *s;
    INST("fmi3GetFMUState", M_ANY);
    if (FMUState == NULL) return fmi3Error;
    s = (SavedState *)*FMUState;
    if (s == NULL) {  /* a non-NULL *FMUState is a previous snapshot to overwrite */
        s = (SavedState *)calloc(1, sizeof(SavedState));
        if (s == NULL) { LOG_ERR(c, "fmi3GetFMUState: out of memory"); return fmi3Error; }
    }
    s->magic = CORE_STATE_MAGIC;
    s->d = c->d;
    *FMUState = s;
    return fmi3OK;
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    const SavedState *s = (const SavedState *)FMUState;
    INST("fmi3SetFMUState", M_ANY);
    if (s == NULL || s->magic != CORE_STATE_MAGIC) { LOG_ERR(c, "fmi3SetFMUState: not a state of this FMU"); return fmi3Error; }
    c->d = s->d;
    core_invalidate(c);
    return fmi3OK;
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    INST("fmi3FreeFMUState", M_ANY);
    if (FMUState == NULL || *FMUState == NULL) return fmi3OK;
    free(*FMUState);
    *FMUState = NULL;
    return fmi3OK;
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    INST("fmi3SerializedFMUStateSize", M_ANY);
    (void)FMUState;
    *size = CORE_SERIALIZED_SIZE;
    return fmi3OK;
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    const SavedState *s = (const SavedState *)FMUState;
    INST("fmi3SerializeFMUState", M_ANY);
    if (s == NULL || s->magic != CORE_STATE_MAGIC) { LOG_ERR(c, "fmi3SerializeFMUState: not a state of this FMU"); return fmi3Error; }
    if (size < CORE_SERIALIZED_SIZE) {
        LOG_ERR(c, "fmi3SerializeFMUState: buffer of %u bytes is too small (need %u)", (unsigned)size, (unsigned)CORE_SERIALIZED_SIZE);
        return fmi3Error;
    }
    core_serialize(s, (unsigned char *)serializedState);
    return fmi3OK;
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    SavedState tmp, *s;
    INST("fmi3DeserializeFMUState", M_ANY);
    if (core_deserialize(c, (const unsigned char *)serializedState, size, &tmp, "fmi3DeserializeFMUState") != CORE_OK)
        return fmi3Error;
    s = (SavedState *)*FMUState;
    if (s == NULL) {
        s = (SavedState *)calloc(1, sizeof(SavedState));
        if (s == NULL) { LOG_ERR(c, "fmi3DeserializeFMUState: out of memory"); return fmi3Error; }
    }
    *s = tmp;
    *FMUState = s;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Partial derivatives                                                                             */

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    INST("fmi3GetDirectionalDerivative", M_INIT | M_STEP | M_TERM | M_ERR);
    if (nSeed != nKnowns || nSensitivity != nUnknowns) {
        LOG_ERR(c, "fmi3GetDirectionalDerivative: seed/sensitivity sizes do not match the scalar knowns/unknowns");
        return fmi3Error;
    }
    return st(core_directional(c, unknowns, nUnknowns, knowns, nKnowns, seed, sensitivity,
                               "fmi3GetDirectionalDerivative"));
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    INST("fmi3GetAdjointDerivative", M_ANY);
    (void)unknowns; (void)nUnknowns; (void)knowns; (void)nKnowns; (void)seed; (void)nSeed; (void)sensitivity;
    (void)nSensitivity;
    LOG_ERR(c, "fmi3GetAdjointDerivative: not provided (providesAdjointDerivatives = false)");
    return fmi3Error;
}

/* ---------------------------------------------------------------------------------------------- */
/* Configuration mode, clocks: no structural parameters, no clocks                                 */

fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    INST("fmi3EnterConfigurationMode", M_ANY);
    LOG_ERR(c, "fmi3EnterConfigurationMode: the model has no structural parameters");
    return fmi3Error;
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    INST("fmi3ExitConfigurationMode", M_ANY);
    LOG_ERR(c, "fmi3ExitConfigurationMode: the model has no structural parameters");
    return fmi3Error;
}

#define NO_CLOCKS(fn)                                                                                 \
    INST(fn, M_ANY);                                                                                  \
    if (nValueReferences > 0) { LOG_ERR(c, fn ": the model has no clocks"); return fmi3Error; }      \
    return fmi3OK;

fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)intervals; (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalDecimal")
}

fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)valueReferences; (void)counters; (void)resolutions; (void)qualifiers;
    NO_CLOCKS("fmi3GetIntervalFraction")
}

fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)valueReferences; (void)shifts;
    NO_CLOCKS("fmi3GetShiftDecimal")
}

fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3GetShiftFraction")
}

fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)valueReferences; (void)intervals;
    NO_CLOCKS("fmi3SetIntervalDecimal")
}

fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3SetIntervalFraction")
}

fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)valueReferences; (void)shifts;
    NO_CLOCKS("fmi3SetShiftDecimal")
}

fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)valueReferences; (void)counters; (void)resolutions;
    NO_CLOCKS("fmi3SetShiftFraction")
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    INST("fmi3EvaluateDiscreteStates", M_ANY);
    return fmi3OK;  /* no discrete states */
}

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    INST("fmi3UpdateDiscreteStates", M_STEP);
    /* no discrete states, no time or state events: one iteration and nothing changes */
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Model Exchange                                                                                  */

#define INST_ME(fn, mask)                                                                           \
    INST(fn, mask);                                                                                 \
    if (c->kind != CORE_ME) { LOG_ERR(c, fn ": instance was created for co-simulation"); return fmi3Error; }

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    INST_ME("fmi3EnterContinuousTimeMode", M_STEP);
    c->d.continuous_mode = 1.0;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    INST_ME("fmi3CompletedIntegratorStep", M_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    INST_ME("fmi3SetTime", M_STEP);
    if (!isfinite(time)) { LOG_ERR(c, "fmi3SetTime: time is not finite"); return fmi3Error; }
    c->d.time = time;
    return fmi3OK;
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[], size_t nContinuousStates) {
    INST_ME("fmi3SetContinuousStates", M_STEP);
    return st(core_set_states(c, continuousStates, nContinuousStates, "fmi3SetContinuousStates"));
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[], size_t nContinuousStates) {
    INST_ME("fmi3GetContinuousStateDerivatives", M_INIT | M_STEP | M_TERM | M_ERR);
    return st(core_derivatives(c, derivatives, nContinuousStates, "fmi3GetContinuousStateDerivatives"));
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    INST_ME("fmi3GetEventIndicators", M_INIT | M_STEP | M_TERM | M_ERR);
    (void)eventIndicators;
    if (nEventIndicators != 0) { LOG_ERR(c, "fmi3GetEventIndicators: the model has no event indicators"); return fmi3Error; }
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    INST_ME("fmi3GetContinuousStates", M_INIT | M_STEP | M_TERM | M_ERR);
    if (nContinuousStates != M_NX) {
        LOG_ERR(c, "fmi3GetContinuousStates: n=%u, expected %d", (unsigned)nContinuousStates, M_NX);
        return fmi3Error;
    }
    memcpy(continuousStates, c->d.x, sizeof(double) * M_NX);
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    int i;
    INST_ME("fmi3GetNominalsOfContinuousStates", M_ANY);
    if (nContinuousStates != M_NX) {
        LOG_ERR(c, "fmi3GetNominalsOfContinuousStates: n=%u, expected %d", (unsigned)nContinuousStates, M_NX);
        return fmi3Error;
    }
    for (i = 0; i < M_NX; ++i) nominals[i] = M_X_NOMINAL[i];
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    INST("fmi3GetNumberOfEventIndicators", M_ANY);
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    INST("fmi3GetNumberOfContinuousStates", M_ANY);
    *nContinuousStates = M_NX;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------------------------- */
/* Co-Simulation                                                                                   */

fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    INST("fmi3EnterStepMode", M_STEP);
    if (c->kind != CORE_CS) { LOG_ERR(c, "fmi3EnterStepMode: instance was created for model exchange"); return fmi3Error; }
    return fmi3OK;  /* without event mode the instance is in step mode after initialization */
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    INST("fmi3GetOutputDerivatives", M_ANY);
    (void)valueReferences; (void)orders; (void)values; (void)nValues;
    if (nValueReferences == 0) return fmi3OK;
    LOG_ERR(c, "fmi3GetOutputDerivatives: not provided (maxOutputDerivativeOrder = 0)");
    return fmi3Error;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    CoreStatus s;
    INST("fmi3DoStep", M_STEP);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (c->kind != CORE_CS) { LOG_ERR(c, "fmi3DoStep: instance was created for model exchange"); return fmi3Error; }
    s = core_do_step(c, currentCommunicationPoint, communicationStepSize, "fmi3DoStep");
    if (eventHandlingNeeded) *eventHandlingNeeded = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (earlyReturn) *earlyReturn = fmi3False;
    if (lastSuccessfulTime) *lastSuccessfulTime = c->d.time;
    return st(s);
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference, fmi3Float64 activationTime) {
    INST("fmi3ActivateModelPartition", M_ANY);
    (void)clockReference; (void)activationTime;
    LOG_ERR(c, "fmi3ActivateModelPartition: the FMU does not support scheduled execution");
    return fmi3Error;
}
