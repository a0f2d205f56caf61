/* The fused selective-scan node, drivemamba::SelectiveScan, as an onnxruntime custom operator,
 * and its layer's causal convolution with SiLU, drivemamba::CausalConv1dSiLU (below).
 *
 * onnxruntime loads this library (SessionOptions.register_custom_ops_library) and calls its
 * RegisterCustomOps, which adds the operator's domain to the session options. The kernel reads
 * the node's eight inputs in place (u, delta, z [batch, d, L]; A [d, N]; B, C [batch, N, L];
 * D, delta_bias [d]; attribute delta_softplus; with attribute layout = 1, u, delta, z and the
 * output are [batch, L, d] and B, C [batch, L, N], and reverse = 1 runs from the last step back),
 * lays B and C out as [batch, L, N] with N padded to a multiple of 8 where they are not already
 * (the layout of ../../model/csrc/selective_scan.c, linked into the same library), and writes
 * the output straight into onnxruntime's buffer, on threads of this library's own (below).
 *
 * The ABI is declared here, not included: onnxruntime's Python wheel ships no C headers. Only
 * what this file uses is declared, at the positions onnxruntime's C API fixes for good (its
 * function table is append-only; positions checked against onnxruntime 1.32's own table and a
 * live custom op). OrtApi slots used (zero-based): 0 CreateStatus, 26 CreateCustomOpDomain,
 * 27 CustomOpDomain_Add, 28 AddCustomOpDomain, 51 GetTensorMutableData, 60 GetTensorElementType,
 * 61 GetDimensionsCount, 62 GetDimensions, 65 GetTensorTypeAndShape, 86
 * KernelInfoGetAttribute_int64, 88 KernelContext_GetInputCount, 90 KernelContext_GetInput, 91
 * KernelContext_GetOutput, 93 ReleaseStatus, 99 ReleaseTensorTypeAndShapeInfo. The operator
 * struct is OrtCustomOp at version 16, the first with CreateKernelV2 / KernelComputeV2 (which
 * return an error status instead of aborting).
 */
#include "../../model/csrc/selective_scan.h"

#include <omp.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* --- the parts of onnxruntime's C ABI this file uses ------------------------------------- */

typedef struct OrtStatus OrtStatus;
typedef struct OrtValue OrtValue;
typedef struct OrtKernelInfo OrtKernelInfo;
typedef struct OrtKernelContext OrtKernelContext;
typedef struct OrtSessionOptions OrtSessionOptions;
typedef struct OrtCustomOpDomain OrtCustomOpDomain;
typedef struct OrtTensorTypeAndShapeInfo OrtTensorTypeAndShapeInfo;

enum { ORT_INVALID_ARGUMENT = 2, ORT_FAIL = 1 };                 /* OrtErrorCode */
enum { ELEMENT_UNDEFINED = 0, ELEMENT_FLOAT = 1 };               /* ONNXTensorElementDataType */
enum { INPUT_OUTPUT_REQUIRED = 0 };                              /* OrtCustomOpInputOutputCharacteristic */
enum { MEM_TYPE_DEFAULT = 0 };                                   /* OrtMemType */
#define API_VERSION 16   /* the OrtApi version asked for and the OrtCustomOp version given */
#define API_SLOTS 100    /* the slots up to the last one used */

typedef struct {         /* OrtApi, as an array of function pointers */
    void *slot[API_SLOTS];
} OrtApi;

typedef struct {
    const OrtApi *(*GetApi)(uint32_t version);
    const char *(*GetVersionString)(void);
} OrtApiBase;

typedef struct OrtCustomOp OrtCustomOp;
struct OrtCustomOp {
    uint32_t version;
    void *(*CreateKernel)(const OrtCustomOp *, const OrtApi *, const OrtKernelInfo *);
    const char *(*GetName)(const OrtCustomOp *);
    const char *(*GetExecutionProviderType)(const OrtCustomOp *);
    int (*GetInputType)(const OrtCustomOp *, size_t index);
    size_t (*GetInputTypeCount)(const OrtCustomOp *);
    int (*GetOutputType)(const OrtCustomOp *, size_t index);
    size_t (*GetOutputTypeCount)(const OrtCustomOp *);
    void (*KernelCompute)(void *kernel, OrtKernelContext *);
    void (*KernelDestroy)(void *kernel);
    int (*GetInputCharacteristic)(const OrtCustomOp *, size_t index);
    int (*GetOutputCharacteristic)(const OrtCustomOp *, size_t index);
    int (*GetInputMemoryType)(const OrtCustomOp *, size_t index);
    int (*GetVariadicInputMinArity)(const OrtCustomOp *);
    int (*GetVariadicInputHomogeneity)(const OrtCustomOp *);
    int (*GetVariadicOutputMinArity)(const OrtCustomOp *);
    int (*GetVariadicOutputHomogeneity)(const OrtCustomOp *);
    OrtStatus *(*CreateKernelV2)(const OrtCustomOp *, const OrtApi *, const OrtKernelInfo *, void **kernel);
    OrtStatus *(*KernelComputeV2)(void *kernel, OrtKernelContext *);
    void *later_versions[8]; /* InferOutputShapeFn ... ReleaseAliasMap: read from version 17 on */
};

/* The slots, typed. */
#define API(api, index, type) ((type)(api)->slot[index])
#define CreateStatus(api) API(api, 0, OrtStatus *(*)(int, const char *))
#define CreateCustomOpDomain(api) API(api, 26, OrtStatus *(*)(const char *, OrtCustomOpDomain **))
#define CustomOpDomain_Add(api) API(api, 27, OrtStatus *(*)(OrtCustomOpDomain *, const OrtCustomOp *))
#define AddCustomOpDomain(api) API(api, 28, OrtStatus *(*)(OrtSessionOptions *, OrtCustomOpDomain *))
#define GetTensorMutableData(api) API(api, 51, OrtStatus *(*)(OrtValue *, void **))
#define GetTensorElementType(api) API(api, 60, OrtStatus *(*)(const OrtTensorTypeAndShapeInfo *, int *))
#define GetDimensionsCount(api) API(api, 61, OrtStatus *(*)(const OrtTensorTypeAndShapeInfo *, size_t *))
#define GetDimensions(api) API(api, 62, OrtStatus *(*)(const OrtTensorTypeAndShapeInfo *, int64_t *, size_t))
#define GetTensorTypeAndShape(api) API(api, 65, OrtStatus *(*)(const OrtValue *, OrtTensorTypeAndShapeInfo **))
#define KernelInfoGetAttribute_int64(api) API(api, 86, OrtStatus *(*)(const OrtKernelInfo *, const char *, int64_t *))
#define KernelContext_GetInputCount(api) API(api, 88, OrtStatus *(*)(const OrtKernelContext *, size_t *))
#define KernelContext_GetInput(api) API(api, 90, OrtStatus *(*)(const OrtKernelContext *, size_t, const OrtValue **))
#define KernelContext_GetOutput(api) \
    API(api, 91, OrtStatus *(*)(OrtKernelContext *, size_t, const int64_t *, size_t, OrtValue **))
#define ReleaseStatus(api) API(api, 93, void (*)(OrtStatus *))
#define ReleaseTensorTypeAndShapeInfo(api) API(api, 99, void (*)(OrtTensorTypeAndShapeInfo *))

/* --- the scan kernel ---------------------------------------------------------------------- */

#define INPUTS 8 /* u, delta, A, B, C, D, z, delta_bias */

static int scan_threads = 0; /* 0: OpenMP's default */

/* The threads the scan runs on (the runtime sets its session's intra-op count). */
void drivemamba_ort_set_threads(int threads) { scan_threads = threads > 0 ? threads : 0; }

/* --- threads ------------------------------------------------------------------------------ */

/* The kernels split their work over threads of this library's own, each running one slice of
 * the channels with a single OpenMP thread, rather than over an OpenMP team: a team's workers
 * spin for a while after every parallel region (GNU OpenMP's default, and the process's
 * OpenMP is torch's, tuned for torch), and here they would spin on the cores that onnxruntime's
 * next node runs on (nano: ~17 ms a frame). These threads end with their slice. */
#define MAX_THREADS 64

typedef struct {
    int (*run)(const void *call, int64_t c0, int64_t c1); /* a kernel on channels [c0, c1) */
    const void *call;
    int64_t c0, c1;
    int status;
} slice;

static void *run_slice(void *arg) {
    slice *part = arg;
    part->status = part->run(part->call, part->c0, part->c1);
    return NULL;
}

/* run(call, c0, c1) over d channels in slices of whole 8-channel blocks, one thread a slice (the
 * first on the caller's); a thread that cannot start runs its slice on the caller. 0 or the
 * first failing slice's status. */
static int over_channels(int (*run)(const void *, int64_t, int64_t), const void *call, int64_t d) {
    int threads = scan_threads ? scan_threads : omp_get_max_threads();
    const int64_t blocks = (d + VW - 1) / VW;
    if (threads > MAX_THREADS) threads = MAX_THREADS;
    if (threads > blocks) threads = (int)(blocks > 0 ? blocks : 1);
    slice parts[MAX_THREADS];
    pthread_t ids[MAX_THREADS];
    int started[MAX_THREADS] = {0};
    for (int i = 0; i < threads; ++i) {
        const int64_t c0 = blocks * i / threads * VW, c1 = blocks * (i + 1) / threads * VW;
        parts[i] = (slice){run, call, c0, c1 < d ? c1 : d, 0};
    }
    for (int i = 1; i < threads; ++i) started[i] = pthread_create(&ids[i], NULL, run_slice, &parts[i]) == 0;
    run_slice(&parts[0]);
    int status = parts[0].status;
    for (int i = 1; i < threads; ++i) {
        if (started[i])
            pthread_join(ids[i], NULL);
        else
            run_slice(&parts[i]);
        if (!status) status = parts[i].status;
    }
    return status;
}

/* --- the kernel --------------------------------------------------------------------------- */

typedef struct {
    const OrtApi *api;
    int softplus;
    int64_t layout;  /* 0: mamba's [batch, d, L] (the default); 1: [batch, L, d] rows */
    int64_t reverse; /* 1: from the last step to the first (rows layout only); default 0 */
} kernel;

/* Evaluate a call returning OrtStatus*; on an error, return it from the enclosing function. */
#define TRY(call)                         \
    do {                                  \
        OrtStatus *status_ = (call);      \
        if (status_) return status_;      \
    } while (0)

static OrtStatus *error(const OrtApi *api, int code, const char *message) { /* the message is copied */
    return CreateStatus(api)(code, message);
}

/* Input i's float data and shape (rank must be `rank`). */
static OrtStatus *tensor(const OrtApi *api, OrtKernelContext *context, size_t i, size_t rank, const float **data,
                         int64_t *dims) {
    const OrtValue *value = NULL;
    TRY(KernelContext_GetInput(api)(context, i, &value));
    if (!value) return error(api, ORT_INVALID_ARGUMENT, "drivemamba operator: an input is missing");
    OrtTensorTypeAndShapeInfo *info = NULL;
    TRY(GetTensorTypeAndShape(api)(value, &info));
    int type = ELEMENT_UNDEFINED;
    size_t count = 0;
    OrtStatus *status = GetTensorElementType(api)(info, &type);
    if (!status) status = GetDimensionsCount(api)(info, &count);
    if (!status && count == rank) status = GetDimensions(api)(info, dims, rank);
    ReleaseTensorTypeAndShapeInfo(api)(info);
    if (status) return status;
    if (type != ELEMENT_FLOAT) return error(api, ORT_INVALID_ARGUMENT, "drivemamba operator: inputs must be float32");
    if (count != rank) return error(api, ORT_INVALID_ARGUMENT, "drivemamba operator: an input has the wrong rank");
    return GetTensorMutableData(api)((OrtValue *)value, (void **)data);
}

/* One scan node's inputs, for its channel slices. */
typedef struct {
    const float **in; /* u, delta, A (unused: the padded copy below), B, C, D, z, delta_bias */
    const float *A, *B, *C;
    float *out;
    int softplus, reverse;
    int64_t batch, d, L, Np, strides[3];
} scan_call;

static int scan_slice(const void *arg, int64_t c0, int64_t c1) {
    const scan_call *s = arg;
    const float *const *in = s->in;
    const int64_t *st = s->strides, c = c0 * st[2]; /* where channel c0 starts in u, delta, z, out */
    return drivemamba_scan_fwd_strided(in[0] + c, st, in[1] + c, st, s->A + c0 * s->Np, s->B, s->C, in[5] + c0,
                                       in[6] + c, st, in[7] + c0, s->softplus, s->reverse, s->out + c, st, s->batch,
                                       c1 - c0, s->L, s->Np, 1);
}

static OrtStatus *compute(void *op_kernel, OrtKernelContext *context) {
    const kernel *k = op_kernel;
    const OrtApi *api = k->api;
    static const size_t ranks[INPUTS] = {3, 3, 2, 3, 3, 1, 3, 1};
    const float *in[INPUTS];
    int64_t dims[INPUTS][3];
    size_t count = 0;
    TRY(KernelContext_GetInputCount(api)(context, &count));
    if (count != INPUTS) return error(api, ORT_INVALID_ARGUMENT, "SelectiveScan takes 8 inputs");
    for (size_t i = 0; i < INPUTS; ++i) TRY(tensor(api, context, i, ranks[i], &in[i], dims[i]));
    /* layout 0: u [batch, d, L], B [batch, N, L]; layout 1: u [batch, L, d], B [batch, L, N] */
    const int rows = k->layout == 1;
    const int64_t batch = dims[0][0], d = dims[0][rows ? 2 : 1], L = dims[0][rows ? 1 : 2], N = dims[2][1];
    int fits = dims[2][0] == d && dims[5][0] == d && dims[7][0] == d && N > 0 && N <= MAX_STATE;
    for (int i = 1; i < INPUTS; i += 5) /* delta (1), z (6): like u */
        fits = fits && dims[i][0] == dims[0][0] && dims[i][1] == dims[0][1] && dims[i][2] == dims[0][2];
    for (int i = 3; i <= 4; ++i) /* B, C */
        fits = fits && dims[i][0] == batch && dims[i][1] == (rows ? L : N) && dims[i][2] == (rows ? N : L);
    if (!fits) return error(api, ORT_INVALID_ARGUMENT, "SelectiveScan: input shapes do not match (see the schema)");

    OrtValue *output = NULL;
    TRY(KernelContext_GetOutput(api)(context, 0, dims[0], 3, &output));
    float *out = NULL;
    TRY(GetTensorMutableData(api)(output, (void **)&out));
    if (batch * d * L == 0) return NULL;

    /* A [d, Np] and B, C [batch, L, Np], N padded with zeros: a padded state never decays
     * (A = 0), never receives (B = 0) and is never read (C = 0). In the rows layout with N a
     * multiple of 8, B and C are read in place. */
    const int64_t Np = (N + VW - 1) / VW * VW;
    const int copy_bc = !rows || Np != N;
    float *A = calloc((size_t)(d * Np + (copy_bc ? 2 * batch * L * Np : 0)), sizeof(float));
    if (!A) return error(api, ORT_FAIL, "SelectiveScan: out of memory");
    for (int64_t c = 0; c < d; ++c) memcpy(A + c * Np, in[2] + c * N, sizeof(float) * (size_t)N);
    const float *B = in[3], *C = in[4];
    if (copy_bc) {
        float *Bp = A + d * Np, *Cp = Bp + batch * L * Np;
        for (int64_t b = 0; b < batch; ++b)
            for (int64_t n = 0; n < N; ++n)
                for (int64_t t = 0; t < L; ++t) {
                    const int64_t from = rows ? (b * L + t) * N + n : (b * N + n) * L + t;
                    Bp[(b * L + t) * Np + n] = in[3][from];
                    Cp[(b * L + t) * Np + n] = in[4][from];
                }
        B = Bp, C = Cp;
    }
    /* (batch, step, channel) strides of u, delta, z and out, in either layout */
    const scan_call call = {in, A, B, C, out, k->softplus, (int)k->reverse, batch, d, L, Np,
                            {rows ? L * d : d * L, rows ? d : 1, rows ? 1 : L}};
    const int failed = over_channels(scan_slice, &call, d);
    free(A);
    return failed ? error(api, ORT_FAIL, "SelectiveScan: the scan kernel failed") : NULL;
}

/* --- the operator ------------------------------------------------------------------------- */

static OrtStatus *create_kernel(const OrtCustomOp *op, const OrtApi *api, const OrtKernelInfo *info, void **out) {
    (void)op;
    int64_t softplus = 0;
    OrtStatus *status = KernelInfoGetAttribute_int64(api)(info, "delta_softplus", &softplus);
    if (status) ReleaseStatus(api)(status); /* absent: no softplus, the schema's default */
    int64_t layout = 0;
    status = KernelInfoGetAttribute_int64(api)(info, "layout", &layout);
    if (status) ReleaseStatus(api)(status); /* absent: mamba's layout, as files before the attribute */
    if (layout != 0 && layout != 1) return error(api, ORT_INVALID_ARGUMENT, "SelectiveScan: layout must be 0 or 1");
    int64_t reverse = 0;
    status = KernelInfoGetAttribute_int64(api)(info, "reverse", &reverse);
    if (status) ReleaseStatus(api)(status); /* absent: forward in time */
    if (reverse != 0 && !(reverse == 1 && layout == 1))
        return error(api, ORT_INVALID_ARGUMENT, "SelectiveScan: reverse = 1 needs layout = 1");
    kernel *k = malloc(sizeof(kernel));
    if (!k) return error(api, ORT_FAIL, "SelectiveScan: out of memory");
    k->api = api;
    k->softplus = softplus != 0;
    k->layout = layout;
    k->reverse = reverse;
    *out = k;
    return NULL;
}

static void destroy_kernel(void *k) { free(k); }
static const char *op_name(const OrtCustomOp *op) { (void)op; return "SelectiveScan"; }
static const char *op_provider(const OrtCustomOp *op) { (void)op; return NULL; } /* the CPU */
static int float_type(const OrtCustomOp *op, size_t i) { (void)op; (void)i; return ELEMENT_FLOAT; }
static size_t input_count(const OrtCustomOp *op) { (void)op; return INPUTS; }
static size_t output_count(const OrtCustomOp *op) { (void)op; return 1; }
static int required(const OrtCustomOp *op, size_t i) { (void)op; (void)i; return INPUT_OUTPUT_REQUIRED; }
static int default_memory(const OrtCustomOp *op, size_t i) { (void)op; (void)i; return MEM_TYPE_DEFAULT; }
static int one(const OrtCustomOp *op) { (void)op; return 1; }

/* An operator of float inputs and one float output, all required, on the CPU. */
#define FLOAT_OP(name_fn, input_count_fn, create_fn, compute_fn)                                              \
    {                                                                                                       \
        .version = API_VERSION, .GetName = name_fn, .GetExecutionProviderType = op_provider,                \
        .GetInputType = float_type, .GetInputTypeCount = input_count_fn, .GetOutputType = float_type,       \
        .GetOutputTypeCount = output_count, .KernelDestroy = destroy_kernel,                                \
        .GetInputCharacteristic = required, .GetOutputCharacteristic = required,                            \
        .GetInputMemoryType = default_memory, .GetVariadicInputMinArity = one,                              \
        .GetVariadicInputHomogeneity = one, .GetVariadicOutputMinArity = one,                               \
        .GetVariadicOutputHomogeneity = one, .CreateKernelV2 = create_fn, .KernelComputeV2 = compute_fn,    \
    }

static const OrtCustomOp selective_scan_op = FLOAT_OP(op_name, input_count, create_kernel, compute);

/* --- drivemamba::CausalConv1dSiLU: x [batch, L, d], weight [d, 1, K], bias [d] -> [batch, L, d];
 * attribute reverse (0 or 1): over the time-reversed sequence --------------------------------- */

/* One convolution node's inputs, for its channel slices. */
typedef struct {
    const float *x, *w, *bias;
    float *out;
    int reverse;
    int64_t batch, L, d, K;
} conv_call;

static int conv_slice(const void *arg, int64_t c0, int64_t c1) {
    const conv_call *s = arg;
    const int64_t strides[3] = {s->L * s->d, s->d, 1};
    return drivemamba_causal_conv1d_silu(s->x + c0, strides, s->w + c0 * s->K, s->bias + c0, s->reverse, s->out + c0,
                                         s->d, s->batch, s->L, c1 - c0, s->K, 1);
}

static OrtStatus *compute_conv(void *op_kernel, OrtKernelContext *context) {
    const kernel *k = op_kernel;
    const OrtApi *api = k->api;
    const float *x, *w, *bias;
    int64_t xd[3], wd[3], bd[1];
    size_t count = 0;
    TRY(KernelContext_GetInputCount(api)(context, &count));
    if (count != 3) return error(api, ORT_INVALID_ARGUMENT, "CausalConv1dSiLU takes 3 inputs");
    TRY(tensor(api, context, 0, 3, &x, xd));
    TRY(tensor(api, context, 1, 3, &w, wd));
    TRY(tensor(api, context, 2, 1, &bias, bd));
    const int64_t batch = xd[0], L = xd[1], d = xd[2], K = wd[2];
    if (wd[0] != d || wd[1] != 1 || bd[0] != d || K < 1 || K > 16)
        return error(api, ORT_INVALID_ARGUMENT, "CausalConv1dSiLU: weight must be [d, 1, K <= 16], bias [d]");
    OrtValue *output = NULL;
    TRY(KernelContext_GetOutput(api)(context, 0, xd, 3, &output));
    float *out = NULL;
    TRY(GetTensorMutableData(api)(output, (void **)&out));
    if (batch * L * d == 0) return NULL;
    const conv_call call = {x, w, bias, out, (int)k->reverse, batch, L, d, K};
    const int failed = over_channels(conv_slice, &call, d);
    return failed ? error(api, ORT_FAIL, "CausalConv1dSiLU: the kernel failed") : NULL;
}

static OrtStatus *create_conv_kernel(const OrtCustomOp *op, const OrtApi *api, const OrtKernelInfo *info,
                                     void **out) {
    (void)op;
    int64_t reverse = 0;
    OrtStatus *status = KernelInfoGetAttribute_int64(api)(info, "reverse", &reverse);
    if (status) ReleaseStatus(api)(status); /* absent: causal in time */
    if (reverse != 0 && reverse != 1) return error(api, ORT_INVALID_ARGUMENT, "CausalConv1dSiLU: reverse must be 0 or 1");
    kernel *k = calloc(1, sizeof(kernel));
    if (!k) return error(api, ORT_FAIL, "CausalConv1dSiLU: out of memory");
    k->api = api;
    k->reverse = reverse;
    *out = k;
    return NULL;
}

static const char *conv_name(const OrtCustomOp *op) { (void)op; return "CausalConv1dSiLU"; }
static size_t conv_input_count(const OrtCustomOp *op) { (void)op; return 3; }

static const OrtCustomOp causal_conv_op = FLOAT_OP(conv_name, conv_input_count, create_conv_kernel, compute_conv);

/* onnxruntime's entry point: add the "drivemamba" domain with its two operators to the options. The
 * domain outlives every session that uses it (onnxruntime keeps the pointer), so it is never
 * released; one per registration, a few bytes. */
__attribute__((visibility("default"))) OrtStatus *RegisterCustomOps(OrtSessionOptions *options,
                                                                    const OrtApiBase *base) {
    const OrtApi *api = base->GetApi(API_VERSION);
    if (!api) return NULL; /* a runtime older than 1.16: cannot even report the error */
    OrtCustomOpDomain *domain = NULL;
    TRY(CreateCustomOpDomain(api)("drivemamba", &domain));
    TRY(CustomOpDomain_Add(api)(domain, &selective_scan_op));
    TRY(CustomOpDomain_Add(api)(domain, &causal_conv_op));
    return AddCustomOpDomain(api)(options, domain);
}
