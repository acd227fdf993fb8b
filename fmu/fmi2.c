/* FMI 2.0 Co-Simulation interface of the beltarm plant: instance life cycle, variable access by value
 * reference (the table in variables.h, generated with modelDescription.xml from one list) and doStep.
 * The equations are in model.c. */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "description.h"
#include "model.h"
#include "variables.h"

typedef enum { STATE_INSTANTIATED, STATE_INITIALIZATION, STATE_STEPPING, STATE_TERMINATED, STATE_ERROR } State;

typedef struct {
    Model model;
    State state;
    char *instance_name;
    fmi2CallbackFunctions callbacks;
    fmi2Boolean logging_on;
    char message[512];
} Instance;

static void log_message(const Instance *inst, fmi2Status status, const char *category, const char *format, ...) {
    if (!inst->callbacks.logger) return;
    if (status == fmi2OK && !inst->logging_on) return;
    char text[640];
    va_list args;
    va_start(args, format);
    vsnprintf(text, sizeof(text), format, args);
    va_end(args);
    inst->callbacks.logger(inst->callbacks.componentEnvironment, inst->instance_name, status, category, "%s", text);
}

static fmi2Status fail(Instance *inst, const char *function, const char *problem) {
    log_message(inst, fmi2Error, "logStatusError", "%s: %s", function, problem);
    return fmi2Error;
}

static void set_start_values(Model *m) {
    memset(m, 0, sizeof(*m));
    for (size_t k = 0; k < N_REAL_VARIABLES; k++)
        *(double *)((char *)m + REAL_VARIABLES[k].offset) = REAL_VARIABLES[k].start;
    for (size_t k = 0; k < N_BOOLEAN_VARIABLES; k++)
        *(int *)((char *)m + BOOLEAN_VARIABLES[k].offset) = BOOLEAN_VARIABLES[k].start;
}

/* ------------------------------------------------------------------ life cycle */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    ((Instance *)c)->logging_on = loggingOn;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)fmuResourceLocation;
    (void)visible;
    const char *name = instanceName ? instanceName : "beltarm";
    int ok_type = fmuType == fmi2CoSimulation, ok_guid = fmuGUID && strcmp(fmuGUID, MODEL_GUID) == 0;
    if (!ok_type || !ok_guid) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                              !ok_type ? "fmi2Instantiate: only Co-Simulation is supported"
                                       : "fmi2Instantiate: GUID %s does not match this binary's %s",
                              fmuGUID ? fmuGUID : "(null)", MODEL_GUID);
        return NULL;
    }
    Instance *inst = calloc(1, sizeof(Instance));
    if (!inst) return NULL;
    inst->instance_name = malloc(strlen(name) + 1);
    if (!inst->instance_name) {
        free(inst);
        return NULL;
    }
    strcpy(inst->instance_name, name);
    if (functions) inst->callbacks = *functions;
    inst->logging_on = loggingOn;
    inst->state = STATE_INSTANTIATED;
    set_start_values(&inst->model);
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = c;
    if (!inst) return;
    free(inst->instance_name);
    free(inst);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    Instance *inst = c;
    if (inst->state != STATE_INSTANTIATED) return fail(inst, "fmi2SetupExperiment", "only after fmi2Instantiate");
    inst->model.time = startTime;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Instance *inst = c;
    if (inst->state != STATE_INSTANTIATED)
        return fail(inst, "fmi2EnterInitializationMode", "only after fmi2Instantiate");
    inst->state = STATE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = c;
    if (inst->state != STATE_INITIALIZATION)
        return fail(inst, "fmi2ExitInitializationMode", "only in initialization mode");
    double time = inst->model.time;
    const char *problem = model_initialize(&inst->model, inst->message, sizeof(inst->message));
    inst->model.time = time;
    if (problem) {
        inst->state = STATE_ERROR;
        return fail(inst, "fmi2ExitInitializationMode", problem);
    }
    inst->state = STATE_STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ((Instance *)c)->state = STATE_TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = c;
    set_start_values(&inst->model);
    inst->state = STATE_INSTANTIATED;
    return fmi2OK;
}

/* ------------------------------------------------------------------ variables */

static int may_set(const Instance *inst, int kind) {
    switch (kind) {
    case KIND_INPUT: return inst->state != STATE_TERMINATED && inst->state != STATE_ERROR;
    case KIND_TUNABLE: return inst->state != STATE_TERMINATED && inst->state != STATE_ERROR;
    case KIND_FIXED: return inst->state == STATE_INSTANTIATED || inst->state == STATE_INITIALIZATION;
    default: return 0;
    }
}

/* In initialization mode the outputs follow the parameters set so far. */
static fmi2Status refresh_initial_outputs(Instance *inst) {
    if (inst->state != STATE_INITIALIZATION) return fmi2OK;
    Model trial = inst->model;
    const char *problem = model_initialize(&trial, inst->message, sizeof(inst->message));
    if (problem) return fail(inst, "fmi2GetReal", problem);
    inst->model = trial;
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *inst = c;
    if (inst->state == STATE_ERROR) return fail(inst, "fmi2GetReal", "the instance is in an error state");
    fmi2Status status = refresh_initial_outputs(inst);
    if (status != fmi2OK) return status;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= N_REAL_VARIABLES) {
            snprintf(inst->message, sizeof(inst->message), "no Real variable with value reference %u", vr[k]);
            return fail(inst, "fmi2GetReal", inst->message);
        }
        value[k] = *(const double *)((const char *)&inst->model + REAL_VARIABLES[vr[k]].offset);
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *inst = c;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= N_REAL_VARIABLES) {
            snprintf(inst->message, sizeof(inst->message), "no Real variable with value reference %u", vr[k]);
            return fail(inst, "fmi2SetReal", inst->message);
        }
        const RealVariable *var = &REAL_VARIABLES[vr[k]];
        if (!may_set(inst, var->kind)) {
            snprintf(inst->message, sizeof(inst->message), "%s cannot be set now", var->name);
            return fail(inst, "fmi2SetReal", inst->message);
        }
        if (!isfinite(value[k])) {
            snprintf(inst->message, sizeof(inst->message), "%s = %g: expected a finite value", var->name, value[k]);
            return fail(inst, "fmi2SetReal", inst->message);
        }
        *(double *)((char *)&inst->model + var->offset) = value[k];
    }
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    Instance *inst = c;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= N_BOOLEAN_VARIABLES) {
            snprintf(inst->message, sizeof(inst->message), "no Boolean variable with value reference %u", vr[k]);
            return fail(inst, "fmi2GetBoolean", inst->message);
        }
        value[k] = *(const int *)((const char *)&inst->model + BOOLEAN_VARIABLES[vr[k]].offset) ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    Instance *inst = c;
    for (size_t k = 0; k < nvr; k++) {
        if (vr[k] >= N_BOOLEAN_VARIABLES) {
            snprintf(inst->message, sizeof(inst->message), "no Boolean variable with value reference %u", vr[k]);
            return fail(inst, "fmi2SetBoolean", inst->message);
        }
        const BooleanVariable *var = &BOOLEAN_VARIABLES[vr[k]];
        if (!may_set(inst, var->kind)) {
            snprintf(inst->message, sizeof(inst->message), "%s cannot be set now", var->name);
            return fail(inst, "fmi2SetBoolean", inst->message);
        }
        *(int *)((char *)&inst->model + var->offset) = value[k] ? 1 : 0;
    }
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    (void)value;
    return nvr == 0 ? fmi2OK : fail(c, "fmi2GetInteger", vr ? "the model has no Integer variables" : "no variables");
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    (void)value;
    return nvr == 0 ? fmi2OK : fail(c, "fmi2SetInteger", vr ? "the model has no Integer variables" : "no variables");
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    (void)value;
    return nvr == 0 ? fmi2OK : fail(c, "fmi2GetString", vr ? "the model has no String variables" : "no variables");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    (void)value;
    return nvr == 0 ? fmi2OK : fail(c, "fmi2SetString", vr ? "the model has no String variables" : "no variables");
}

/* ------------------------------------------------------------------ FMU state: a copy of the model */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    Instance *inst = c;
    Model *copy = *FMUstate ? *FMUstate : malloc(sizeof(Model));
    if (!copy) return fail(inst, "fmi2GetFMUstate", "out of memory");
    *copy = inst->model;
    *FMUstate = copy;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    Instance *inst = c;
    if (!FMUstate) return fail(inst, "fmi2SetFMUstate", "no state given");
    inst->model = *(Model *)FMUstate;
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    (void)c;
    free(*FMUstate);
    *FMUstate = NULL;
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    (void)FMUstate;
    (void)size;
    return fail(c, "fmi2SerializedFMUstateSize", "serialization is not supported");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    (void)FMUstate;
    (void)serializedState;
    (void)size;
    return fail(c, "fmi2SerializeFMUstate", "serialization is not supported");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    (void)serializedState;
    (void)size;
    (void)FMUstate;
    return fail(c, "fmi2DeSerializeFMUstate", "serialization is not supported");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return fail(c, "fmi2GetDirectionalDerivative", "not provided");
}

/* ------------------------------------------------------------------ co-simulation */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail(c, "fmi2SetRealInputDerivatives", "inputs are held constant over a step");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return fail(c, "fmi2GetRealOutputDerivatives", "not provided");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    (void)currentCommunicationPoint;
    Instance *inst = c;
    if (inst->state != STATE_STEPPING) return fail(inst, "fmi2DoStep", "only after fmi2ExitInitializationMode");
    if (!(communicationStepSize > 0.0) || !isfinite(communicationStepSize)) {
        snprintf(inst->message, sizeof(inst->message), "communicationStepSize = %g: expected > 0 s",
                 communicationStepSize);
        return fail(inst, "fmi2DoStep", inst->message);
    }
    const char *problem = model_check_parameters(&inst->model, inst->message, sizeof(inst->message));
    if (problem) return fail(inst, "fmi2DoStep", problem);
    if (model_do_step(&inst->model, communicationStepSize) != 0) {
        snprintf(inst->message, sizeof(inst->message),
                 "the state became non-finite at t = %g s (step %g s); kept the state before the step",
                 inst->model.time, communicationStepSize);
        return fail(inst, "fmi2DoStep", inst->message);
    }
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { return fail(c, "fmi2CancelStep", "steps are synchronous"); }

static fmi2Status no_status(fmi2Component c, const char *function) {
    return fail(c, function, "no asynchronous steps: nothing to report");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Instance *inst = c;
    if (s == fmi2LastSuccessfulTime) {
        *value = inst->model.time;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetRealStatus");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetStringStatus");
}
