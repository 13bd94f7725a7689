/* Compiled kernels of the per-control-step work that is many small array operations in numpy.
 *
 * Inside a camera control step the software render leaves the CPU caches cold, and each numpy call then
 * costs 5-15 µs of dispatch for a few hundred flops.  These kernels do the same arithmetic in one call each.
 * vtwam_gym.sensors.xense keeps the numpy implementation as the fallback (no compiler at install time) and
 * as the reference the tests hold these kernels to.
 *
 * Arguments are objects with the buffer protocol (numpy arrays): C-contiguous, float64 ('d') or int64 (the
 * contact fields of mjData, strided views of its contact structs, are read through their strides), and
 * every size and index is checked before anything is written, so a wrong argument raises instead of
 * reading or writing out of bounds.  Where MuJoCo's headers were found at build time (VTWAM_MUJOCO_HEADERS),
 * the kernels of the last section also take MjModel and MjData objects, read their structs in place and call
 * MuJoCo itself (see there).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <math.h>
#include <string.h>

/* ------------------------------------------------------------------ buffers */

enum { KIND_F64, KIND_I64, KIND_F32, KIND_I32, KIND_BOOL };

typedef struct {
    Py_buffer view;
    int held;
    Py_ssize_t shape[2], strides[2];  /* a view made here (struct_field) points its shape and strides at these */
} Buffer;

static int format_is(const Py_buffer *view, int kind) {
    const char *fmt = view->format ? view->format : "B";
    if (*fmt == '<' || *fmt == '=' || *fmt == '@') fmt++;
    switch (kind) {
    case KIND_F64: return view->itemsize == 8 && strcmp(fmt, "d") == 0;
    case KIND_F32: return view->itemsize == 4 && strcmp(fmt, "f") == 0;
    case KIND_I32: return view->itemsize == 4 && strcmp(fmt, "i") == 0;
    case KIND_BOOL: return view->itemsize == 1 && strcmp(fmt, "?") == 0;
    default: return view->itemsize == 8 && (strcmp(fmt, "l") == 0 || strcmp(fmt, "q") == 0);
    }
}

static const char *kind_name(int kind) {
    return kind == KIND_F64 ? "float64" : kind == KIND_F32 ? "float32" : kind == KIND_I32 ? "int32"
           : kind == KIND_BOOL ? "bool" : "int64";
}

/* Get a C-contiguous buffer of `kind` holding `expected` items (or any count when expected < 0). */
static int get_buffer(PyObject *obj, Buffer *buf, int kind, int writable, Py_ssize_t expected, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &buf->view, flags) != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous%s %s array", name,
                     writable ? " writable" : "", kind_name(kind));
        return -1;
    }
    buf->held = 1;
    if (!format_is(&buf->view, kind)) {
        PyErr_Format(PyExc_ValueError, "%s must have dtype %s", name, kind_name(kind));
        return -1;
    }
    Py_ssize_t count = buf->view.len / buf->view.itemsize;
    if (expected >= 0 && count != expected) {
        PyErr_Format(PyExc_ValueError, "%s must hold %zd values, got %zd", name, expected, count);
        return -1;
    }
    return 0;
}

static Py_ssize_t count_of(const Buffer *buf) { return buf->view.len / buf->view.itemsize; }

/* Get a strided (any layout) buffer of `kind` with `ndim` dimensions; the trailing dimension, if any, must
 * hold `width` items, and the leading one `rows` (when rows >= 0). */
static int get_strided(PyObject *obj, Buffer *buf, int kind, int ndim, Py_ssize_t rows, Py_ssize_t width,
                       const char *name) {
    if (PyObject_GetBuffer(obj, &buf->view, PyBUF_RECORDS_RO) != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be a %s array", name, kind_name(kind));
        return -1;
    }
    buf->held = 1;
    if (!format_is(&buf->view, kind)) {
        PyErr_Format(PyExc_ValueError, "%s must have dtype %s", name, kind_name(kind));
        return -1;
    }
    const Py_ssize_t *shape = buf->view.shape;
    if (buf->view.ndim != ndim || (rows >= 0 && shape[0] != rows) || (ndim == 2 && shape[1] != width)) {
        if (ndim == 2) {
            PyErr_Format(PyExc_ValueError, "%s must have shape (%zd, %zd)", name, rows, width);
        } else {
            PyErr_Format(PyExc_ValueError, "%s must have shape (%zd,)", name, rows);
        }
        return -1;
    }
    return 0;
}

/* Item (i, j) of a strided buffer, as a pointer to its first byte. */
static inline const char *item_at(const Buffer *buf, Py_ssize_t i, Py_ssize_t j) {
    const Py_buffer *v = &buf->view;
    return (const char *)v->buf + i * v->strides[0] + (v->ndim == 2 ? j * v->strides[1] : 0);
}

/* A number argument as a double into *out: 0, or -1 with Python's TypeError set. */
static int double_argument(PyObject *obj, double *out) {
    *out = PyFloat_AsDouble(obj);
    return *out == -1.0 && PyErr_Occurred() ? -1 : 0;
}

/* 0 if a kernel got `expected` arguments, else -1 with a TypeError naming the kernel. */
static int expect_arguments(const char *kernel, Py_ssize_t nargs, Py_ssize_t expected) {
    if (nargs == expected) return 0;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", kernel, expected, nargs);
    return -1;
}

static void release_all(Buffer *bufs, int n) {
    for (int i = 0; i < n; i++) {
        if (bufs[i].held) PyBuffer_Release(&bufs[i].view);
    }
}

static int indices_within(const Buffer *buf, Py_ssize_t limit, const char *name) {
    const long long *idx = (const long long *)buf->view.buf;
    for (Py_ssize_t i = 0, n = count_of(buf); i < n; i++) {
        if (idx[i] < 0 || idx[i] >= limit) {
            PyErr_Format(PyExc_ValueError, "%s[%zd] = %lld is outside [0, %zd)", name, i, idx[i], limit);
            return -1;
        }
    }
    return 0;
}

#ifdef VTWAM_MUJOCO_HEADERS
/* The control step's MuJoCo calls (the IK's kinematics, the physics substeps) made from C, without a Python call
 * and its argument conversion for each.  Compiled where MuJoCo's headers were found at build time (setup.py);
 * the functions are those of the libmujoco that the mujoco package loaded, bound at run time (bind_mujoco, from
 * vtwam_gym.numerics), and used only where that library is the version of the headers, so the struct layouts
 * agree.  MuJoCo's errors are caught as its Python bindings catch them: a thread-local log handler jumps back
 * out of MuJoCo on an error, which is raised as mujoco.FatalError; warnings go on to the global handler. */
#include <mujoco/mujoco.h>
#include <setjmp.h>

typedef void (*mj_model_data_fn)(const mjModel *, mjData *);
typedef void (*mj_jac_site_fn)(const mjModel *, const mjData *, mjtNum *, mjtNum *, int);
typedef mjfLogHandler (*mj_set_handler_fn)(mjfLogHandler);
typedef mjfLogHandler (*mj_get_handler_fn)(void);

static struct {
    mj_model_data_fn step, kinematics, com_pos;
    mj_jac_site_fn jac_site;
    mj_set_handler_fn set_thread_handler;
    mj_get_handler_fn global_handler;
    PyObject *model_type, *data_type, *fatal_error;  /* mujoco.MjModel, mujoco.MjData, mujoco.FatalError */
} mujoco_api;

/* The jump buffer of the innermost guarded MuJoCo call on this thread (each call keeps its own on its stack and
 * restores the outer one: a kernel may run inside another's MuJoCo call, from a Python callback). */
static _Thread_local jmp_buf *mujoco_error_jump;
static _Thread_local char mujoco_error_message[1024];

static void on_mujoco_log(const mjLogMessage *message) {
    if (message->level >= mjLOG_ERROR && mujoco_error_jump) {
        snprintf(mujoco_error_message, sizeof(mujoco_error_message), "%s", message->subject);
        longjmp(*mujoco_error_jump, 1);
    }
    const mjfLogHandler global = mujoco_api.global_handler();
    if (global) global(message);
}

/* A guarded region: GUARD_BEGIN(name) ... GUARD_FAILED(name) ... GUARD_END(name).  The code after GUARD_BEGIN
 * runs with MuJoCo's errors caught; after GUARD_FAILED, the code that runs when one was (the message in
 * mujoco_error_message); GUARD_END restores the outer handler and jump buffer on either path. */
#define GUARD_BEGIN(name)                                                                  \
    jmp_buf name##_jump;                                                                   \
    jmp_buf *const name##_outer = mujoco_error_jump;                                       \
    const mjfLogHandler name##_previous = mujoco_api.set_thread_handler(on_mujoco_log);    \
    mujoco_error_jump = &name##_jump;                                                      \
    if (setjmp(name##_jump) == 0) {
#define GUARD_FAILED(name) } else {
#define GUARD_END(name)                                                                    \
    }                                                                                      \
    mujoco_error_jump = name##_outer;                                                      \
    mujoco_api.set_thread_handler(name##_previous);

/* bind_mujoco(mj_step, mj_kinematics, mj_comPos, mj_jacSite, set_thread_log_handler, global_log_handler,
 *             mj_version (addresses), MjModel, MjData, FatalError) -> bool: whether the library is the
 * headers' version (else nothing is bound and the MuJoCo-calling kernels refuse to run). */
static PyObject *bind_mujoco(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (expect_arguments("bind_mujoco", nargs, 10)) return NULL;
    void *address[7];
    for (int i = 0; i < 7; i++) {
        address[i] = PyLong_AsVoidPtr(args[i]);
        if (!address[i]) {
            if (!PyErr_Occurred()) PyErr_Format(PyExc_ValueError, "bind_mujoco: function address %d is null", i);
            return NULL;
        }
    }
    for (int i = 7; i < 10; i++) {
        if (!PyType_Check(args[i])) {
            PyErr_Format(PyExc_TypeError, "bind_mujoco: argument %d must be a type", i);
            return NULL;
        }
    }
    int (*version)(void) = (int (*)(void))address[6];
    if (version() != mjVERSION_HEADER) Py_RETURN_FALSE;
    mujoco_api.step = (mj_model_data_fn)address[0];
    mujoco_api.kinematics = (mj_model_data_fn)address[1];
    mujoco_api.com_pos = (mj_model_data_fn)address[2];
    mujoco_api.jac_site = (mj_jac_site_fn)address[3];
    mujoco_api.set_thread_handler = (mj_set_handler_fn)address[4];
    mujoco_api.global_handler = (mj_get_handler_fn)address[5];
    PyObject *types[3] = {args[7], args[8], args[9]};
    PyObject **slots[3] = {&mujoco_api.model_type, &mujoco_api.data_type, &mujoco_api.fatal_error};
    for (int i = 0; i < 3; i++) {
        Py_INCREF(types[i]);
        Py_XSETREF(*slots[i], types[i]);
    }
    Py_RETURN_TRUE;
}

/* The mjModel or mjData behind a mujoco.MjModel or mujoco.MjData (its `_address`), or NULL with an error set. */
static void *mujoco_struct(PyObject *obj, PyObject *type, const char *name) {
    if (!mujoco_api.step) {
        PyErr_SetString(PyExc_RuntimeError, "the MuJoCo-calling kernels are not bound (vtwam_gym.numerics)");
        return NULL;
    }
    const int is_instance = PyObject_IsInstance(obj, type);
    if (is_instance <= 0) {
        if (is_instance == 0) PyErr_Format(PyExc_TypeError, "%s must be a %s", name, ((PyTypeObject *)type)->tp_name);
        return NULL;
    }
    PyObject *address = PyObject_GetAttrString(obj, "_address");
    if (!address) return NULL;
    void *pointer = PyLong_AsVoidPtr(address);
    Py_DECREF(address);
    if (!pointer && !PyErr_Occurred()) PyErr_Format(PyExc_ValueError, "%s has a null address", name);
    return pointer;
}

/* A view made here of `rows` rows of a MuJoCo struct field (`width` items of `kind` each, or one where width is
 * 0), `row_stride` bytes apart, where a kernel reads an MjModel or MjData in place of a numpy view (held = 0:
 * nothing to release). */
static void struct_field(Buffer *buf, const void *first, Py_ssize_t rows, Py_ssize_t row_stride, Py_ssize_t width,
                         int kind) {
    memset(buf, 0, sizeof(*buf));
    Py_buffer *v = &buf->view;
    v->buf = (void *)first;
    v->itemsize = kind == KIND_I32 ? 4 : 8;
    v->format = kind == KIND_I32 ? "i" : "d";
    v->readonly = 1;
    v->ndim = width > 0 ? 2 : 1;
    buf->shape[0] = rows, buf->shape[1] = width;
    buf->strides[0] = row_stride, buf->strides[1] = v->itemsize;
    v->shape = buf->shape;
    v->strides = buf->strides;
    v->len = rows * (width > 0 ? width : 1) * v->itemsize;
}

/* data's contact fields as strided views (the arguments that are not NULL): geom (ncon, 2) int32, efc_address
 * (ncon,) int32, pos (ncon, 3) and dist (ncon,) float64. */
static void contact_views(const mjData *d, Buffer *geom, Buffer *efc_address, Buffer *pos, Buffer *dist) {
    const mjContact *c = d->contact;
    const Py_ssize_t n = d->ncon, stride = sizeof(mjContact);
    if (geom) struct_field(geom, c->geom, n, stride, 2, KIND_I32);
    if (efc_address) struct_field(efc_address, &c->efc_address, n, stride, 0, KIND_I32);
    if (pos) struct_field(pos, c->pos, n, stride, 3, KIND_F64);
    if (dist) struct_field(dist, &c->dist, n, stride, 0, KIND_F64);
}

/* Whether obj is a mujoco.MjData (once the MuJoCo calls are bound). */
static int is_mjdata(PyObject *obj) {
    return mujoco_api.data_type && PyObject_TypeCheck(obj, (PyTypeObject *)mujoco_api.data_type);
}
#endif  /* VTWAM_MUJOCO_HEADERS */

/* numpy's minimum/maximum: a NaN operand propagates (a C comparison alone would drop it). */
static inline double min_nan(double a, double b) { return (a < b || isnan(a)) ? a : b; }
static inline double max_nan(double a, double b) { return (a > b || isnan(a)) ? a : b; }

/* ------------------------------------------------------------- xense model */

/* GCC and clang compile a version per instruction set and pick one at load time (the package is built
 * wherever it is installed, so -march=native would not be safe for a wheel that travels).  Without fused
 * multiply-adds (-ffp-contract=off) every version rounds the same way. */
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && !defined(__APPLE__)
#define VECTOR_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#else
#define VECTOR_CLONES
#endif

/* Four doubles as one value: GCC and clang map it onto the widest registers of each clone (two SSE2 halves,
 * one AVX2 register, ...).  Loads and stores through memcpy need no alignment. */
typedef double double4 __attribute__((vector_size(32)));

static inline double4 load4(const double *from) {
    double4 value;
    memcpy(&value, from, sizeof(value));
    return value;
}

/* out (rows, cols) = a (rows, inner) @ b (inner, cols); rows of b flagged all-zero (b_row_nonzero, or NULL)
 * are skipped.  Each output row is accumulated in registers over the inner index, 20 columns at a time as
 * five independent sums (one sum alone would wait on its own additions), then 4 at a time, then singly. */
VECTOR_CLONES
static void matmul(const double *restrict a, const double *restrict b, double *restrict out, int rows,
                   int inner, int cols, const unsigned char *restrict b_row_nonzero) {
    for (int i = 0; i < rows; i++) {
        const double *a_row = a + (Py_ssize_t)i * inner;
        double *out_row = out + (Py_ssize_t)i * cols;
        int j = 0;
        for (; j + 20 <= cols; j += 20) {  /* (the sensor's rows are 20 taxels wide) */
            double4 acc0 = {0.0, 0.0, 0.0, 0.0}, acc1 = acc0, acc2 = acc0, acc3 = acc0, acc4 = acc0;
            for (int k = 0; k < inner; k++) {
                if (b_row_nonzero && !b_row_nonzero[k]) continue;
                const double *b_row = b + (Py_ssize_t)k * cols + j;
                const double scale = a_row[k];
                acc0 += scale * load4(b_row);
                acc1 += scale * load4(b_row + 4);
                acc2 += scale * load4(b_row + 8);
                acc3 += scale * load4(b_row + 12);
                acc4 += scale * load4(b_row + 16);
            }
            memcpy(out_row + j, &acc0, sizeof(acc0));
            memcpy(out_row + j + 4, &acc1, sizeof(acc1));
            memcpy(out_row + j + 8, &acc2, sizeof(acc2));
            memcpy(out_row + j + 12, &acc3, sizeof(acc3));
            memcpy(out_row + j + 16, &acc4, sizeof(acc4));
        }
        for (; j + 4 <= cols; j += 4) {
            double4 acc = {0.0, 0.0, 0.0, 0.0};
            for (int k = 0; k < inner; k++) {
                if (b_row_nonzero && !b_row_nonzero[k]) continue;
                acc += a_row[k] * load4(b + (Py_ssize_t)k * cols + j);
            }
            memcpy(out_row + j, &acc, sizeof(acc));
        }
        for (; j < cols; j++) {
            double acc = 0.0;
            for (int k = 0; k < inner; k++) {
                if (b_row_nonzero && !b_row_nonzero[k]) continue;
                acc += a_row[k] * b[(Py_ssize_t)k * cols + j];
            }
            out_row[j] = acc;
        }
    }
}

/* Step 4 of the model on one pad: traction dz * per_dz (per_dz: the pad's force per unit of summed dz) and
 * shear = traction x compliance clipped at +-h, plus the bulge: bulge_gain x the central difference of the
 * smoothed field, zero beyond the frame.  `zeros` holds cols + 2 zeros and `padded` cols + 2 doubles of
 * scratch: rows are read through a zero-bordered copy, so the inner loops have no branches to vectorise. */
VECTOR_CLONES
static void traction_and_shear(const double *restrict smooth, const double *restrict dz, const double per_dz[3],
                               double compliance, double thickness, double bulge_gain, int rows, int cols,
                               const double *restrict zeros, double *restrict padded, double *restrict fx,
                               double *restrict fy, double *restrict fz, double *restrict dx,
                               double *restrict dy) {
    padded[0] = padded[cols + 1] = 0.0;
    for (int r = 0; r < rows; r++) {
        const Py_ssize_t start = (Py_ssize_t)r * cols;
        const double *row = smooth + start;
        const double *up = r + 1 < rows ? row + cols : zeros, *down = r > 0 ? row - cols : zeros;
        memcpy(padded + 1, row, sizeof(double) * cols);
        for (int c = 0; c < cols; c++) {
            const Py_ssize_t i = start + c;
            fx[i] = dz[i] * per_dz[0];
            fy[i] = dz[i] * per_dz[1];
            fz[i] = dz[i] * per_dz[2];
            dx[i] = min_nan(max_nan(fx[i] * compliance, -thickness), thickness) + bulge_gain * (up[c] - down[c]);
            dy[i] = min_nan(max_nan(fy[i] * compliance, -thickness), thickness)
                    + bulge_gain * (padded[c + 2] - padded[c]);
        }
    }
}

/* out[i] = (float)values[i]: rounded to nearest, as numpy's astype(float32). */
VECTOR_CLONES
static void to_float32(const double *restrict values, float *restrict out, Py_ssize_t n) {
    for (Py_ssize_t i = 0; i < n; i++) out[i] = (float)values[i];
}

/* The sim Xense model of every pad in one pass; see XensePads.measure (numpy) for the same steps in words.
 *
 * xense_measure(sensordata, raw_depth (P, R, C), site_xpos, site_xmat, contact_address (P,), frame_sites (P,),
 *               basis_r (R, R), basis_c (C, C), spectral_filter (R, C),
 *               params [depth_scale, gel_thickness, shear_compliance, bulge_gain],
 *               deformation_out (P, 3, R, C), force_out (P, 3, R, C), wrench_out (P, 6)
 *               [, observation_out (P, 3, R, C) float32 or None]) -> None
 *
 * raw_depth: the taxels' penetration depths in the pads' row-major order (taxel_depths) [m]; sensordata: for the
 * pads' contact sensors.  basis_r and basis_c are the orthonormal sine bases (symmetric); bulge_gain is -nu*h / (2*pitch), the factor
 * on the central difference of the smoothed indentation.  Channels of the outputs: x, y, z.  observation_out,
 * if given, receives deformation_out in float32 (the environment's tactile observation).
 */
#define XENSE_MAX_SIDE 1024
#define XENSE_MAX_PADS 64

enum { XM_SENSORDATA, XM_RAW_DEPTH, XM_XPOS, XM_XMAT, XM_CONTACT, XM_SITES, XM_BASIS_R, XM_BASIS_C, XM_FILTER,
       XM_PARAMS, XM_DEFORMATION, XM_FORCE, XM_WRENCH, XM_OBSERVATION, XM_NBUF };
static const char *xense_names[XM_NBUF] = {"sensordata", "raw_depth", "site_xpos", "site_xmat", "contact_address",
                                           "frame_sites", "basis_r", "basis_c", "spectral_filter", "params",
                                           "deformation_out", "force_out", "wrench_out", "observation_out"};

/* Acquire and check xense_measure's buffers: b[i] from objs[i], except where objs[i] is NULL (b[i] already a
 * view made here) or, for the optional observation, None.  0, or -1 with an error set. */
static int xense_buffers(PyObject *const *objs, Buffer *b) {
    const char *const *names = xense_names;
    if (get_buffer(objs[XM_SITES], &b[XM_SITES], KIND_I64, 0, -1, names[XM_SITES])) return -1;
    const Py_ssize_t pads = count_of(&b[XM_SITES]);
    if (get_buffer(objs[XM_BASIS_R], &b[XM_BASIS_R], KIND_F64, 0, -1, names[XM_BASIS_R])
        || get_buffer(objs[XM_BASIS_C], &b[XM_BASIS_C], KIND_F64, 0, -1, names[XM_BASIS_C]))
        return -1;
    /* (the limits keep every size product below 2^40: no overflow in the counts that follow) */
    if (count_of(&b[XM_BASIS_R]) > XENSE_MAX_SIDE * XENSE_MAX_SIDE
        || count_of(&b[XM_BASIS_C]) > XENSE_MAX_SIDE * XENSE_MAX_SIDE || pads < 1 || pads > XENSE_MAX_PADS) {
        PyErr_Format(PyExc_ValueError, "the taxel grid may be at most %d x %d and the pads 1 to %d",
                     XENSE_MAX_SIDE, XENSE_MAX_SIDE, XENSE_MAX_PADS);
        return -1;
    }
    const int rows = (int)lround(sqrt((double)count_of(&b[XM_BASIS_R])));
    const int cols = (int)lround(sqrt((double)count_of(&b[XM_BASIS_C])));
    if ((Py_ssize_t)rows * rows != count_of(&b[XM_BASIS_R]) || (Py_ssize_t)cols * cols != count_of(&b[XM_BASIS_C])
        || rows < 1 || cols < 1) {
        PyErr_SetString(PyExc_ValueError, "basis_r and basis_c must be square and non-empty");
        return -1;
    }
    const Py_ssize_t taxels = (Py_ssize_t)rows * cols;
    if ((objs[XM_SENSORDATA] && get_buffer(objs[XM_SENSORDATA], &b[XM_SENSORDATA], KIND_F64, 0, -1,
                                           names[XM_SENSORDATA]))
        || (objs[XM_XPOS] && get_buffer(objs[XM_XPOS], &b[XM_XPOS], KIND_F64, 0, -1, names[XM_XPOS]))
        || (objs[XM_XMAT]
            && get_buffer(objs[XM_XMAT], &b[XM_XMAT], KIND_F64, 0, 3 * count_of(&b[XM_XPOS]), names[XM_XMAT]))
        || get_buffer(objs[XM_RAW_DEPTH], &b[XM_RAW_DEPTH], KIND_F64, 0, pads * taxels, names[XM_RAW_DEPTH])
        || get_buffer(objs[XM_CONTACT], &b[XM_CONTACT], KIND_I64, 0, pads, names[XM_CONTACT])
        || get_buffer(objs[XM_FILTER], &b[XM_FILTER], KIND_F64, 0, taxels, names[XM_FILTER])
        || get_buffer(objs[XM_PARAMS], &b[XM_PARAMS], KIND_F64, 0, 4, names[XM_PARAMS])
        || get_buffer(objs[XM_DEFORMATION], &b[XM_DEFORMATION], KIND_F64, 1, pads * 3 * taxels,
                      names[XM_DEFORMATION])
        || get_buffer(objs[XM_FORCE], &b[XM_FORCE], KIND_F64, 1, pads * 3 * taxels, names[XM_FORCE])
        || get_buffer(objs[XM_WRENCH], &b[XM_WRENCH], KIND_F64, 1, pads * 6, names[XM_WRENCH])
        || (objs[XM_OBSERVATION] && objs[XM_OBSERVATION] != Py_None
            && get_buffer(objs[XM_OBSERVATION], &b[XM_OBSERVATION], KIND_F32, 1, pads * 3 * taxels,
                          names[XM_OBSERVATION])))
        return -1;
    if (count_of(&b[XM_XPOS]) % 3 != 0) {
        PyErr_SetString(PyExc_ValueError, "site_xpos must hold (nsite, 3) values");
        return -1;
    }
    /* 10 values from each contact address */
    if (indices_within(&b[XM_CONTACT], count_of(&b[XM_SENSORDATA]) - 9, names[XM_CONTACT])
        || indices_within(&b[XM_SITES], count_of(&b[XM_XPOS]) / 3, names[XM_SITES]))
        return -1;
    return 0;
}

/* The model on the buffers xense_buffers checked; 0, or -1 with MemoryError set. */
static int xense_compute(const Buffer *b) {
    const Py_ssize_t pads = count_of(&b[XM_SITES]);
    const int rows = (int)lround(sqrt((double)count_of(&b[XM_BASIS_R])));
    const int cols = (int)lround(sqrt((double)count_of(&b[XM_BASIS_C])));
    const Py_ssize_t taxels = (Py_ssize_t)rows * cols;
    const int with_observation = b[XM_OBSERVATION].view.buf != NULL;
    const double *sensordata = b[XM_SENSORDATA].view.buf, *site_xpos = b[XM_XPOS].view.buf;
    const double *site_xmat = b[XM_XMAT].view.buf, *basis_r = b[XM_BASIS_R].view.buf;
    const double *basis_c = b[XM_BASIS_C].view.buf;
    const double *spectral_filter = b[XM_FILTER].view.buf, *params = b[XM_PARAMS].view.buf;
    const double *raw_depth = b[XM_RAW_DEPTH].view.buf;
    const long long *contact = b[XM_CONTACT].view.buf;
    const long long *sites = b[XM_SITES].view.buf;
    double *deformation = b[XM_DEFORMATION].view.buf, *force = b[XM_FORCE].view.buf;
    double *wrench = b[XM_WRENCH].view.buf;
    const double depth_scale = params[0], thickness = params[1], compliance = params[2], bulge_gain = params[3];

    /* depth, spectrum, filtered spectrum's half product, smoothed field: (R, C) each; a zero row and a padded
     * row (C + 2 each); a flag per row */
    double *scratch = PyMem_Malloc(sizeof(double) * (4 * taxels + 2 * (cols + 2)) + rows);
    if (!scratch) {
        PyErr_NoMemory();
        return -1;
    }
    double *depth = scratch, *spectrum = scratch + taxels, *half = scratch + 2 * taxels;
    double *smooth = scratch + 3 * taxels;
    double *zeros = scratch + 4 * taxels, *padded = zeros + cols + 2;
    memset(zeros, 0, sizeof(double) * (cols + 2));
    unsigned char *row_nonzero = (unsigned char *)(padded + cols + 2);

    /* The GIL stays held: another thread could otherwise rewrite the indices checked above. */
    for (Py_ssize_t p = 0; p < pads; p++) {
        /* 1. Indentation [mm], clipped at the gel thickness. */
        const double *pad_depth = raw_depth + p * taxels;
        for (int r = 0; r < rows; r++) {
            unsigned char any = 0;
            for (int c = 0; c < cols; c++) {
                const Py_ssize_t i = (Py_ssize_t)r * cols + c;
                depth[i] = min_nan(pad_depth[i] * depth_scale, thickness);
                any |= depth[i] != 0.0;
            }
            row_nonzero[r] = any;
        }
        /* 2. Screened-Poisson smoothing in the sine basis: smooth = B_r (F o (B_r d B_c)) B_c (bases symmetric). */
        matmul(basis_r, depth, spectrum, rows, rows, cols, row_nonzero);
        matmul(spectrum, basis_c, half, rows, cols, cols, NULL);
        for (Py_ssize_t i = 0; i < taxels; i++) half[i] *= spectral_filter[i];
        matmul(basis_r, half, spectrum, rows, rows, cols, NULL);
        matmul(spectrum, basis_c, smooth, rows, cols, cols, NULL);

        double *dx = deformation + p * 3 * taxels, *dy = dx + taxels, *dz = dy + taxels;
        double total = 0.0;
        for (Py_ssize_t i = 0; i < taxels; i++) {
            dz[i] = max_nan(smooth[i], 0.0);
            total += dz[i];
        }
        /* 3. The pad's wrench from its net-force contact sensor [found, force, torque, centroid], world frame:
         * the pad feels -F and, about its centre c, -(T + (p - c) x F); rotated into the pad frame (F R). */
        const double *sensed = sensordata + contact[p];
        const double *f = sensed + 1, *torque = sensed + 4, *centroid = sensed + 7;
        const double *centre = site_xpos + 3 * sites[p], *rot = site_xmat + 9 * sites[p];
        const double lever[3] = {centroid[0] - centre[0], centroid[1] - centre[1], centroid[2] - centre[2]};
        const double world[6] = {
            -f[0], -f[1], -f[2],
            -(torque[0] + (lever[1] * f[2] - lever[2] * f[1])),
            -(torque[1] + (lever[2] * f[0] - lever[0] * f[2])),
            -(torque[2] + (lever[0] * f[1] - lever[1] * f[0])),
        };
        double *w = wrench + 6 * p;
        for (int half_index = 0; half_index < 2; half_index++) {
            const double *v = world + 3 * half_index;
            for (int j = 0; j < 3; j++) {
                /* untouched gel: the pad reads zero, resultant included */
                w[3 * half_index + j] = total > 0.0 ? v[0] * rot[j] + v[1] * rot[3 + j] + v[2] * rot[6 + j] : 0.0;
            }
        }
        /* 4. Traction dz * (Fx, Fy, max(Fz, 0)) / sum(dz); shear and bulge. */
        const double denominator = max_nan(total, DBL_MIN);
        const double per_dz[3] = {w[0] / denominator, w[1] / denominator, max_nan(w[2] / denominator, 0.0)};
        double *fx = force + p * 3 * taxels, *fy = fx + taxels, *fz = fy + taxels;
        traction_and_shear(smooth, dz, per_dz, compliance, thickness, bulge_gain, rows, cols, zeros, padded, fx, fy,
                           fz, dx, dy);
        if (with_observation) to_float32(dx, (float *)b[XM_OBSERVATION].view.buf + p * 3 * taxels, 3 * taxels);
    }
    PyMem_Free(scratch);
    return 0;
}

static PyObject *xense_measure(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != XM_NBUF && expect_arguments("xense_measure", nargs, XM_NBUF - 1)) return NULL;
    Buffer b[XM_NBUF];
    memset(b, 0, sizeof(b));
    PyObject *objs[XM_NBUF];
    for (int i = 0; i < XM_NBUF; i++) objs[i] = i < nargs ? args[i] : NULL;
    PyObject *result = NULL;
    if (!xense_buffers(objs, b) && !xense_compute(b)) {
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(b, XM_NBUF);
    return result;
}

/* ------------------------------------------------------- taxel indentation */

/* The depth channel of MuJoCo's native tactile sensor (mj_computeSensorAcc, mjSENS_TACTILE), without its two
 * slip-speed channels: at every taxel (a vertex of the pad's plate mesh) the penetration depth into each geom
 * in contact with the pad's weld body, by that geom's analytic signed distance.  MuJoCo evaluates the relative
 * velocity and three rotated frame vectors at every penetrating taxel for the slip channels, which the Xense
 * model does not use; without them the depth costs a sixth to a third (benchmarks/indentation_cost.py).  The
 * arithmetic is MuJoCo's, operation for operation (matrix-vector products summed left to right, its min, max
 * and clip, 1/norm scaling), so the depths are bit for bit the native sensor's where MuJoCo is built without
 * fused multiply-adds, as its x86-64 wheels are: tests/test_indentation.py holds them to it. */

/* mjtGeom values of the shapes the distance covers; SHAPE_SKIPPED for geoms the native sensor skips too. */
enum { SHAPE_SKIPPED = -1, SHAPE_PLANE = 0, SHAPE_SPHERE = 2, SHAPE_CAPSULE = 3, SHAPE_ELLIPSOID = 4,
       SHAPE_CYLINDER = 5, SHAPE_BOX = 6 };

/* mju_min and mju_max, up to ties (MuJoCo keeps the first on a tie): a tie only decides the sign of a zero, which
 * the distances below add to a norm or compare with zero, so no depth changes. */
static inline double lesser(double a, double b) { return a < b ? a : b; }
static inline double greater(double a, double b) { return a > b ? a : b; }

/* Signed distance [m] of point (x, y, z) (the geom's frame) to a primitive of half-sizes `size`: negative
 * inside.  Outside a box it is the Euclidean distance; inside, MuJoCo's field that turns from radial at the
 * centre to the face normals at the faces.  Branch-free where MuJoCo branches (both sides computed, one kept),
 * so the loops over taxels vectorise; the kept side's operations are MuJoCo's. */
static inline double box_distance(const double *size, double x, double y, double z) {
    const double ax = fabs(x) - size[0], ay = fabs(y) - size[1], az = fabs(z) - size[2];
    const double bx = greater(ax, 0), by = greater(ay, 0), bz = greater(az, 0);
    const double outer = sqrt(bx * bx + by * by + bz * bz) + lesser(greater(ax, greater(ay, az)), 0);
    double fx = -size[0] / ax, fy = -size[1] / ay, fz = -size[2] / az;
    const double inverse = 1 / sqrt(fx * fx + fy * fy + fz * fz);  /* the norm is >= 1 inside the box */
    fx = x < 0 ? -(fx * inverse) : fx * inverse;
    fy = y < 0 ? -(fy * inverse) : fy * inverse;
    fz = z < 0 ? -(fz * inverse) : fz * inverse;
    const double tx = -ax / fabs(fx), ty = -ay / fabs(fy), tz = -az / fabs(fz);
    const double inner = -lesser(tx, lesser(ty, tz)) * sqrt(fx * fx + fy * fy + fz * fz);
    return (ax >= 0 || ay >= 0 || az >= 0) ? outer : inner;
}

static inline double signed_distance(int shape, const double *size, double x, double y, double z) {
    switch (shape) {
    case SHAPE_PLANE:
        return z;
    case SHAPE_SPHERE:
        return sqrt(x * x + y * y + z * z) - size[0];
    case SHAPE_CAPSULE: {
        const double along = z < -size[1] ? -size[1] : z > size[1] ? size[1] : z;  /* mju_clip */
        const double dz = z - along;
        return sqrt(x * x + y * y + dz * dz) - size[0];
    }
    case SHAPE_ELLIPSOID: {
        const double ax = x / size[0], ay = y / size[1], az = z / size[2];
        const double bx = ax / size[0], by = ay / size[1], bz = az / size[2];
        const double k0 = sqrt(ax * ax + ay * ay + az * az), k1 = sqrt(bx * bx + by * by + bz * bz);
        return k0 * (k0 - 1.0) / k1;
    }
    case SHAPE_CYLINDER: {
        const double radial = sqrt(x * x + y * y) - size[0], axial = fabs(z) - size[1];
        const double out_r = greater(radial, 0), out_a = greater(axial, 0);
        return lesser(greater(radial, axial), 0) + sqrt(out_r * out_r + out_a * out_a);
    }
    default:
        return box_distance(size, x, y, z);
    }
}

/* Radius [m] of a sphere about the geom's origin that holds the primitive (none for a plane: infinite). */
static double bounding_radius(int shape, const double *size) {
    switch (shape) {
    case SHAPE_SPHERE: return size[0];
    case SHAPE_CAPSULE: return size[0] + size[1];
    case SHAPE_ELLIPSOID: return greater(size[0], greater(size[1], size[2]));
    case SHAPE_CYLINDER: return sqrt(size[0] * size[0] + size[1] * size[1]);
    case SHAPE_BOX: return sqrt(size[0] * size[0] + size[1] * size[1] + size[2] * size[2]);
    default: return INFINITY;
    }
}

/* out[j] = the penetration of taxel j into geom `shape` at (pos, mat), where it penetrates; other taxels keep
 * their value.  Taxel j is the plate vertex (vx, vy, vz)[j] (float32, as MuJoCo stores mesh vertices) in the
 * plate geom's frame (plate_pos, plate_mat): MuJoCo's order, rotate into the world, add the plate's position,
 * subtract the geom's, rotate into the geom's frame.  One loop per shape (the switch is outside the loop);
 * the vertices are read as they are, no world-position scratch (a step's caches are cold after the render). */
#define PENETRATE_LOOP(SHAPE)                                                                                  \
    for (Py_ssize_t j = 0; j < n; j++) {                                                                       \
        const double x = vx[j], y = vy[j], z = vz[j];                                                          \
        const double wx = pm[0] * x + pm[1] * y + pm[2] * z + pp[0];                                           \
        const double wy = pm[3] * x + pm[4] * y + pm[5] * z + pp[1];                                           \
        const double wz = pm[6] * x + pm[7] * y + pm[8] * z + pp[2];                                           \
        const double ox = wx - pos[0], oy = wy - pos[1], oz = wz - pos[2];                                     \
        const double lx = mat[0] * ox + mat[3] * oy + mat[6] * oz;                                             \
        const double ly = mat[1] * ox + mat[4] * oy + mat[7] * oz;                                             \
        const double lz = mat[2] * ox + mat[5] * oy + mat[8] * oz;                                             \
        const double dist = lesser(signed_distance(SHAPE, size, lx, ly, lz), 0);                               \
        out[j] = dist != 0 ? -dist : out[j];                                                                   \
    }

VECTOR_CLONES
static void penetrate(int shape, const double *restrict size, const double *restrict pos,
                      const double *restrict mat, const double *restrict pp, const double *restrict pm,
                      const float *restrict vx, const float *restrict vy, const float *restrict vz, Py_ssize_t n,
                      double *restrict out) {
    switch (shape) {
    case SHAPE_PLANE: PENETRATE_LOOP(SHAPE_PLANE) break;
    case SHAPE_SPHERE: PENETRATE_LOOP(SHAPE_SPHERE) break;
    case SHAPE_CAPSULE: PENETRATE_LOOP(SHAPE_CAPSULE) break;
    case SHAPE_ELLIPSOID: PENETRATE_LOOP(SHAPE_ELLIPSOID) break;
    case SHAPE_CYLINDER: PENETRATE_LOOP(SHAPE_CYLINDER) break;
    case SHAPE_BOX: PENETRATE_LOOP(SHAPE_BOX) break;
    default: break;
    }
}
#undef PENETRATE_LOOP

/* taxel_depths(contact_geom (ncon, 2) int32, geom_weld (ngeom,) int64, geom_shape (ngeom,) int64,
 *              geom_size (ngeom, 3), geom_xpos (ngeom, 3), geom_xmat (ngeom, 9), plate_geoms (P,) int64,
 *              plate_reach (P,), vertices (P, 3, N) float32, depth_out (P, N)) -> None
 *
 * depth_out[p, j] >= 0 [m]: the penetration of plate p's vertex j (vertices: x, y, z rows of N, in the plate
 * geom's frame, the mesh's float32 values) into the geoms in contact with the plate's weld body (geom_weld:
 * body_weldid of each geom's body), in the order the contacts first name them; where several penetrate, the
 * last one's depth (as the native sensor writes them).  geom_shape: mjtGeom of each geom, or -1 to skip it.
 * plate_reach: at least the largest |vertex| of each plate [m] (to skip geoms out of reach).  contact_geom is
 * mjData.contact.geom as it is (a strided view of the contact structs), or, where the MuJoCo calls are bound,
 * the MjData itself (its contacts read in place). */
enum { TD_CONTACT, TD_WELD, TD_SHAPE, TD_SIZE, TD_XPOS, TD_XMAT, TD_PLATES, TD_REACH, TD_VERTICES, TD_DEPTH,
       TD_NBUF };
static const char *taxel_names[TD_NBUF] = {"contact_geom", "geom_weld", "geom_shape", "geom_size", "geom_xpos",
                                           "geom_xmat", "plate_geoms", "plate_reach", "vertices", "depth_out"};

/* Acquire and check taxel_depths' buffers: b[i] from objs[i], except where objs[i] is NULL (b[i] already a view
 * made here); contact_geom may also be the MjData itself.  0, or -1 with an error set. */
static int taxel_buffers(PyObject *const *objs, Buffer *b) {
    const char *const *names = taxel_names;
#ifdef VTWAM_MUJOCO_HEADERS
    if (objs[TD_CONTACT] && is_mjdata(objs[TD_CONTACT])) {  /* the MjData itself: its contacts read in place */
        const mjData *d = mujoco_struct(objs[TD_CONTACT], mujoco_api.data_type, "data");
        if (!d) return -1;
        contact_views(d, &b[TD_CONTACT], NULL, NULL, NULL);
    } else
#endif
    if (objs[TD_CONTACT] && get_strided(objs[TD_CONTACT], &b[TD_CONTACT], KIND_I32, 2, -1, 2, names[TD_CONTACT]))
        return -1;
    if (get_buffer(objs[TD_WELD], &b[TD_WELD], KIND_I64, 0, -1, names[TD_WELD])) return -1;
    const Py_ssize_t ngeom = count_of(&b[TD_WELD]);
    for (int i = TD_SIZE; i <= TD_XMAT; i++) {  /* the model's and data's geom fields: (ngeom, 3 or 9) */
        const Py_ssize_t expected = (i == TD_XMAT ? 9 : 3) * ngeom;
        if (objs[i] ? get_buffer(objs[i], &b[i], KIND_F64, 0, expected, names[i]) : count_of(&b[i]) != expected) {
            if (!objs[i]) PyErr_Format(PyExc_ValueError, "geom_weld must hold the model's %zd geoms",
                                       count_of(&b[i]) / (i == TD_XMAT ? 9 : 3));
            return -1;
        }
    }
    if (get_buffer(objs[TD_SHAPE], &b[TD_SHAPE], KIND_I64, 0, ngeom, names[TD_SHAPE])
        || get_buffer(objs[TD_PLATES], &b[TD_PLATES], KIND_I64, 0, -1, names[TD_PLATES])
        || get_buffer(objs[TD_DEPTH], &b[TD_DEPTH], KIND_F64, 1, -1, names[TD_DEPTH]))
        return -1;
    const Py_ssize_t plates = count_of(&b[TD_PLATES]);
    if (plates < 1 || count_of(&b[TD_DEPTH]) % plates != 0) {
        PyErr_Format(PyExc_ValueError, "depth_out must hold the same number of taxels for each of the %zd plates",
                     plates);
        return -1;
    }
    const Py_ssize_t taxels = count_of(&b[TD_DEPTH]) / plates;
    if (get_buffer(objs[TD_REACH], &b[TD_REACH], KIND_F64, 0, plates, names[TD_REACH])
        || get_buffer(objs[TD_VERTICES], &b[TD_VERTICES], KIND_F32, 0, 3 * plates * taxels, names[TD_VERTICES])
        || indices_within(&b[TD_PLATES], ngeom, names[TD_PLATES]))
        return -1;
    return 0;
}

/* The depths on the buffers taxel_buffers checked; 0, or -1 with an error set. */
static int taxel_compute(const Buffer *b) {
    const Py_ssize_t ncon = b[TD_CONTACT].view.shape[0], ngeom = count_of(&b[TD_WELD]);
    const Py_ssize_t plates = count_of(&b[TD_PLATES]), taxels = count_of(&b[TD_DEPTH]) / plates;
    int *touching = PyMem_Malloc(sizeof(int) * (2 * ncon + 1));  /* the touching geoms: at most two per contact */
    if (!touching) {
        PyErr_NoMemory();
        return -1;
    }
    const long long *weld = b[TD_WELD].view.buf, *shape = b[TD_SHAPE].view.buf, *plate_geoms = b[TD_PLATES].view.buf;
    const double *size = b[TD_SIZE].view.buf, *geom_xpos = b[TD_XPOS].view.buf, *geom_xmat = b[TD_XMAT].view.buf;
    const double *reach = b[TD_REACH].view.buf;
    const float *vertices = b[TD_VERTICES].view.buf;
    double *depth = b[TD_DEPTH].view.buf;
    for (Py_ssize_t p = 0; p < plates; p++) {
        const long long plate = plate_geoms[p], plate_weld = weld[plate];
        double *out = depth + p * taxels;
        memset(out, 0, sizeof(double) * taxels);
        /* The other geom of every contact of the plate's weld body, once each, in contact order. */
        int n_touching = 0;
        for (Py_ssize_t k = 0; k < ncon; k++) {
            int g[2];
            memcpy(&g[0], item_at(&b[TD_CONTACT], k, 0), sizeof(int));
            memcpy(&g[1], item_at(&b[TD_CONTACT], k, 1), sizeof(int));
            /* (checked where read: MuJoCo releases the GIL in mj_step, so the contacts are read once, here) */
            if (g[0] < 0 || g[0] >= ngeom || g[1] < 0 || g[1] >= ngeom) {
                PyErr_Format(PyExc_ValueError, "contact_geom[%zd] = (%d, %d) is outside [0, %zd)", k, g[0], g[1],
                             ngeom);
                PyMem_Free(touching);
                return -1;
            }
            for (int side = 0; side < 2; side++) {
                if (weld[g[side]] != plate_weld) continue;
                const int other = g[1 - side];
                int known = 0;
                for (int i = 0; i < n_touching && !known; i++) known = touching[i] == other;
                if (!known) touching[n_touching++] = other;
            }
        }
        const double *plate_pos = geom_xpos + 3 * plate, *plate_mat = geom_xmat + 9 * plate;
        const float *vx = vertices + 3 * p * taxels, *vy = vx + taxels, *vz = vy + taxels;
        for (int i = 0; i < n_touching; i++) {
            const int geom = touching[i];
            const int kind = (int)shape[geom];
            if (kind == SHAPE_SKIPPED) continue;
            const double *pos = geom_xpos + 3 * geom, *mat = geom_xmat + 9 * geom, *half = size + 3 * geom;
            /* A geom whose bounding sphere misses every taxel (with a micrometre to spare for rounding) leaves
             * them all at a positive distance: no taxel would change. */
            const double apart[3] = {pos[0] - plate_pos[0], pos[1] - plate_pos[1], pos[2] - plate_pos[2]};
            if (sqrt(apart[0] * apart[0] + apart[1] * apart[1] + apart[2] * apart[2])
                > bounding_radius(kind, half) + reach[p] + 1e-6)
                continue;
            penetrate(kind, half, pos, mat, plate_pos, plate_mat, vx, vy, vz, taxels, out);
        }
    }
    PyMem_Free(touching);
    return 0;
}

static PyObject *taxel_depths(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (expect_arguments("taxel_depths", nargs, TD_NBUF)) return NULL;
    Buffer b[TD_NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    if (!taxel_buffers(args, b) && !taxel_compute(b)) {
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(b, TD_NBUF);
    return result;
}

/* ------------------------------------------------------------ arm IK step */

/* Unit quaternion [w, x, y, z] with w >= 0 of a rotation matrix (row-major 3x3), by the largest of the four
 * squared components (Shepperd): no cancellation near any angle. */
static void matrix_to_quaternion(const double *m, double *quat) {
    const double trace = m[0] + m[4] + m[8];
    double w, x, y, z;
    if (trace >= m[0] && trace >= m[4] && trace >= m[8]) {
        const double s = 2.0 * sqrt(1.0 + trace);
        w = 0.25 * s, x = (m[7] - m[5]) / s, y = (m[2] - m[6]) / s, z = (m[3] - m[1]) / s;
    } else if (m[0] >= m[4] && m[0] >= m[8]) {
        const double s = 2.0 * sqrt(1.0 + m[0] - m[4] - m[8]);
        w = (m[7] - m[5]) / s, x = 0.25 * s, y = (m[1] + m[3]) / s, z = (m[2] + m[6]) / s;
    } else if (m[4] >= m[8]) {
        const double s = 2.0 * sqrt(1.0 - m[0] + m[4] - m[8]);
        w = (m[2] - m[6]) / s, x = (m[1] + m[3]) / s, y = 0.25 * s, z = (m[5] + m[7]) / s;
    } else {
        const double s = 2.0 * sqrt(1.0 - m[0] - m[4] + m[8]);
        w = (m[3] - m[1]) / s, x = (m[2] + m[6]) / s, y = (m[5] + m[7]) / s, z = 0.25 * s;
    }
    const double norm = sqrt(w * w + x * x + y * y + z * z), sign = w < 0.0 ? -1.0 : 1.0;
    quat[0] = sign * w / norm, quat[1] = sign * x / norm, quat[2] = sign * y / norm, quat[3] = sign * z / norm;
}

/* World-frame axis-angle vector [rad] rotating `current` onto `target` (row-major 3x3 each). */
static void rotation_error(const double *target, const double *current, double *out) {
    double relative[9], quat[4];
    for (int i = 0; i < 3; i++) {
        for (int j = 0; j < 3; j++) {  /* target @ current^T */
            relative[3 * i + j] = target[3 * i] * current[3 * j] + target[3 * i + 1] * current[3 * j + 1]
                                  + target[3 * i + 2] * current[3 * j + 2];
        }
    }
    matrix_to_quaternion(relative, quat);
    const double sin_half = sqrt(quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
    if (sin_half == 0.0) {
        out[0] = out[1] = out[2] = 0.0;
        return;
    }
    const double angle = 2.0 * atan2(sin_half, quat[0]);  /* in [0, pi] since w >= 0 */
    for (int i = 0; i < 3; i++) out[i] = quat[i + 1] * (angle / sin_half);
}

/* Solve the symmetric positive definite system a x = b in place (a: n x n, overwritten by its Cholesky
 * factor; b: n, overwritten by x).  Returns -1 if a is not positive definite, -2 if it holds a NaN. */
static int cholesky_solve(double *a, double *b, int n) {
    for (int j = 0; j < n; j++) {
        double diagonal = a[j * n + j];
        for (int k = 0; k < j; k++) diagonal -= a[j * n + k] * a[j * n + k];
        if (isnan(diagonal)) return -2;
        if (!(diagonal > 0.0)) return -1;
        const double pivot = sqrt(diagonal);
        a[j * n + j] = pivot;
        for (int i = j + 1; i < n; i++) {
            double value = a[i * n + j];
            for (int k = 0; k < j; k++) value -= a[i * n + k] * a[j * n + k];
            a[i * n + j] = value / pivot;
        }
    }
    for (int i = 0; i < n; i++) {  /* L y = b */
        for (int k = 0; k < i; k++) b[i] -= a[i * n + k] * b[k];
        b[i] /= a[i * n + i];
    }
    for (int i = n - 1; i >= 0; i--) {  /* L^T x = y */
        for (int k = i + 1; k < n; k++) b[i] -= a[k * n + i] * b[k];
        b[i] /= a[i * n + i];
    }
    return 0;
}

/* Move a commanded TCP pose by a delta; see CartesianController.command_within_limits (numpy) for the same step.
 *
 * command_pose(target_pos (3,) in/out, target_mat (3, 3) in/out, delta_pos (3,), delta_rot (3,),
 *              measured_pos (3,), workspace_low (3,), workspace_high (3,),
 *              params [max_lead, min_rotation, position_scale, rotation_scale])
 *
 * The deltas are delta_pos x position_scale [m] and delta_rot x rotation_scale [rad] (an action's entries times
 * the per-step limits; 1 and 1 for deltas given in units).  The position moves by delta_pos, is pulled back to within max_lead [m] of measured_pos and clipped to the
 * workspace box; the rotation turns by the world-frame axis-angle vector delta_rot [rad] unless its angle is
 * below min_rotation (Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2, target_mat = R target_mat).
 */
/* The pose update of command_pose (see there): pos (3,) and mat (3x3) in place; delta_pos and delta_rot are
 * multiplied by params[2] and params[3] first. */
static void move_pose(double *pos, double *mat, const double *delta_pos_in, const double *delta_rot_in,
                      const double *measured, const double *low, const double *high, const double *params) {
    const double max_lead = params[0], min_rotation = params[1];
    double delta_pos[3], delta_rot[3];
    for (int i = 0; i < 3; i++) {
        delta_pos[i] = delta_pos_in[i] * params[2];
        delta_rot[i] = delta_rot_in[i] * params[3];
    }
    double moved[3], lead[3];
    for (int i = 0; i < 3; i++) moved[i] = pos[i] + delta_pos[i], lead[i] = moved[i] - measured[i];
    const double lead_norm = sqrt(lead[0] * lead[0] + lead[1] * lead[1] + lead[2] * lead[2]);
    for (int i = 0; i < 3; i++) {
        if (lead_norm > max_lead) moved[i] = measured[i] + lead[i] * (max_lead / lead_norm);
        pos[i] = min_nan(max_nan(moved[i], low[i]), high[i]);
    }
    const double angle = sqrt(delta_rot[0] * delta_rot[0] + delta_rot[1] * delta_rot[1] + delta_rot[2] * delta_rot[2]);
    if (angle >= min_rotation) {
        const double x = delta_rot[0] / angle, y = delta_rot[1] / angle, z = delta_rot[2] / angle;
        const double sine = sin(angle), versine = 1.0 - cos(angle);
        const double turn[9] = {
            1.0 - versine * (y * y + z * z), versine * x * y - sine * z, versine * x * z + sine * y,
            versine * x * y + sine * z, 1.0 - versine * (x * x + z * z), versine * y * z - sine * x,
            versine * x * z - sine * y, versine * y * z + sine * x, 1.0 - versine * (x * x + y * y),
        };
        double turned[9];
        for (int i = 0; i < 3; i++) {
            for (int j = 0; j < 3; j++) {
                turned[3 * i + j] = turn[3 * i] * mat[j] + turn[3 * i + 1] * mat[3 + j] + turn[3 * i + 2] * mat[6 + j];
            }
        }
        memcpy(mat, turned, sizeof(turned));
    }
}

static PyObject *command_pose(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { POS, MAT, DPOS, DROT, MEASURED, LOW, HIGH, PARAMS, NBUF };
    static const char *names[NBUF] = {"target_pos", "target_mat", "delta_pos", "delta_rot", "measured_pos",
                                      "workspace_low", "workspace_high", "params"};
    static const Py_ssize_t sizes[NBUF] = {3, 9, 3, 3, 3, 3, 3, 4};
    if (expect_arguments("command_pose", nargs, NBUF)) return NULL;
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    for (int i = 0; i < NBUF; i++) {
        if (get_buffer(args[i], &b[i], KIND_F64, i <= MAT, sizes[i], names[i])) goto done;
    }
    move_pose(b[POS].view.buf, b[MAT].view.buf, b[DPOS].view.buf, b[DROT].view.buf, b[MEASURED].view.buf,
              b[LOW].view.buf, b[HIGH].view.buf, b[PARAMS].view.buf);
    result = Py_None;
    Py_INCREF(result);
done:
    release_all(b, NBUF);
    return result;
}

#define IK_TASK 6
#define IK_MAX_JOINTS 16

/* One IK iteration of ik_step (see there) into q_out; 0, or -1 with a ValueError set if the damped normal
 * matrix is not positive definite.  A NaN pose or joint vector gives NaN targets (as the numpy solve). */
static int ik_iteration(const double *jacobian, Py_ssize_t nv, const long long *dof, int joints,
                        const double *target_pos, const double *current_pos, const double *target_mat,
                        const double *current_mat, const double *q, const double *rest, const double *low,
                        const double *high, const double *params, double *q_out) {
    const double damping_squared = params[0], gain = params[1];
    double jac[IK_TASK][IK_MAX_JOINTS], normal[IK_TASK * IK_TASK], rhs[IK_TASK], posture[IK_MAX_JOINTS];
    for (int r = 0; r < IK_TASK; r++) {
        for (int c = 0; c < joints; c++) jac[r][c] = jacobian[r * nv + dof[c]];
    }
    for (int i = 0; i < 3; i++) rhs[i] = target_pos[i] - current_pos[i];
    rotation_error(target_mat, current_mat, rhs + 3);
    for (int c = 0; c < joints; c++) posture[c] = gain * (rest[c] - q[c]);
    for (int r = 0; r < IK_TASK; r++) {
        double projected = 0.0;
        for (int c = 0; c < joints; c++) projected += jac[r][c] * posture[c];
        rhs[r] -= projected;
        for (int s = 0; s <= r; s++) {
            double dot = 0.0;
            for (int c = 0; c < joints; c++) dot += jac[r][c] * jac[s][c];
            normal[r * IK_TASK + s] = normal[s * IK_TASK + r] = dot + (r == s ? damping_squared : 0.0);
        }
    }
    const int solved = cholesky_solve(normal, rhs, IK_TASK);
    if (solved == -2) {
        for (int c = 0; c < joints; c++) q_out[c] = NAN;
        return 0;
    }
    if (solved != 0) {
        PyErr_SetString(PyExc_ValueError, "J J^T + damping^2 I is not positive definite (damping must be > 0)");
        return -1;
    }
    for (int c = 0; c < joints; c++) {
        double step = posture[c];
        for (int r = 0; r < IK_TASK; r++) step += jac[r][c] * rhs[r];
        q_out[c] = min_nan(max_nan(q[c] + step, low[c]), high[c]);
    }
    return 0;
}

/* One damped-least-squares IK iteration; see CartesianController.solve_ik (numpy) for the same step.
 *
 * ik_step(jacobian (6, nv), dof_index (n,), target_pos (3,), current_pos (3,), target_mat (3, 3),
 *         current_mat (3, 3), q (n,), rest_q (n,), q_low (n,), q_high (n,), params [damping^2, nullspace_gain],
 *         q_out (n,)) -> None
 *
 * Rows of the Jacobian: translational (3), rotational (3).  With J the arm's columns and e the pose error
 * (position [m], rotation [rad]): posture = gain (rest - q), dq = J^T (J J^T + damping^2 I)^-1 (e - J posture)
 * + posture, q_out = clip(q + dq, q_low, q_high).
 */
static PyObject *ik_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { JAC, DOF, TPOS, CPOS, TMAT, CMAT, Q, REST, LOW, HIGH, PARAMS, QOUT, NBUF };
    static const char *names[NBUF] = {"jacobian", "dof_index", "target_pos", "current_pos", "target_mat",
                                      "current_mat", "q", "rest_q", "q_low", "q_high", "params", "q_out"};
    if (expect_arguments("ik_step", nargs, NBUF)) return NULL;
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    if (get_buffer(args[DOF], &b[DOF], KIND_I64, 0, -1, names[DOF])) goto done;
    const Py_ssize_t joints = count_of(&b[DOF]);
    if (joints < 1 || joints > IK_MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "dof_index must hold 1 to %d joints, got %zd", IK_MAX_JOINTS, joints);
        goto done;
    }
    if (get_buffer(args[JAC], &b[JAC], KIND_F64, 0, -1, names[JAC])) goto done;
    const Py_ssize_t nv = count_of(&b[JAC]) / IK_TASK;
    if (nv * IK_TASK != count_of(&b[JAC])) {
        PyErr_SetString(PyExc_ValueError, "jacobian must hold (6, nv) values");
        goto done;
    }
    if (get_buffer(args[TPOS], &b[TPOS], KIND_F64, 0, 3, names[TPOS])
        || get_buffer(args[CPOS], &b[CPOS], KIND_F64, 0, 3, names[CPOS])
        || get_buffer(args[TMAT], &b[TMAT], KIND_F64, 0, 9, names[TMAT])
        || get_buffer(args[CMAT], &b[CMAT], KIND_F64, 0, 9, names[CMAT])
        || get_buffer(args[Q], &b[Q], KIND_F64, 0, joints, names[Q])
        || get_buffer(args[REST], &b[REST], KIND_F64, 0, joints, names[REST])
        || get_buffer(args[LOW], &b[LOW], KIND_F64, 0, joints, names[LOW])
        || get_buffer(args[HIGH], &b[HIGH], KIND_F64, 0, joints, names[HIGH])
        || get_buffer(args[PARAMS], &b[PARAMS], KIND_F64, 0, 2, names[PARAMS])
        || get_buffer(args[QOUT], &b[QOUT], KIND_F64, 1, joints, names[QOUT])
        || indices_within(&b[DOF], nv, names[DOF]))
        goto done;

    const int solved = ik_iteration(b[JAC].view.buf, nv, b[DOF].view.buf, (int)joints, b[TPOS].view.buf,
                                    b[CPOS].view.buf, b[TMAT].view.buf, b[CMAT].view.buf, b[Q].view.buf,
                                    b[REST].view.buf, b[LOW].view.buf, b[HIGH].view.buf, b[PARAMS].view.buf,
                                    b[QOUT].view.buf);
    if (solved != 0) goto done;
    result = Py_None;
    Py_INCREF(result);
done:
    release_all(b, NBUF);
    return result;
}

/* ------------------------------------------------------- small step checks */

/* contact_taxels(tactile (P*3, R, C) float32, taxels_per_pad, threshold) -> int
 *
 * The most taxels of one pad whose dz (channel 2 of each pad's three) exceeds `threshold`, compared in float32
 * as numpy compares a float32 array with a Python float: the rule of vtwam_gym.sensors.xense.in_contact. */
static PyObject *contact_taxels(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (expect_arguments("contact_taxels", nargs, 3)) return NULL;
    const Py_ssize_t taxels = PyLong_AsSsize_t(args[1]);
    if (taxels == -1 && PyErr_Occurred()) return NULL;
    double threshold;
    if (double_argument(args[2], &threshold)) return NULL;
    Buffer b = {0};
    if (get_buffer(args[0], &b, KIND_F32, 0, -1, "tactile")) {
        release_all(&b, 1);
        return NULL;
    }
    const Py_ssize_t count = count_of(&b);
    if (taxels < 1 || taxels > count / 3 || count % (3 * taxels) != 0) {  /* (no product before the bound) */
        release_all(&b, 1);
        PyErr_Format(PyExc_ValueError, "tactile must hold 3 channels of %zd taxels per pad, got %zd values", taxels,
                     count);
        return NULL;
    }
    const float *tactile = b.view.buf, limit = (float)threshold;
    long most = 0;
    for (Py_ssize_t pad = 0; pad < count / (3 * taxels); pad++) {
        const float *dz = tactile + (3 * pad + 2) * taxels;
        long above = 0;
        for (Py_ssize_t i = 0; i < taxels; i++) above += dz[i] > limit;
        if (above > most) most = above;
    }
    release_all(&b, 1);
    return PyLong_FromLong(most);
}

/* A C-contiguous float32 or float64 buffer (*single: whether float32); 0, or -1 with a ValueError naming it. */
static int get_real_buffer(PyObject *obj, Buffer *buf, const char *name, int *single) {
    if (PyObject_GetBuffer(obj, &buf->view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) {
        PyErr_Format(PyExc_ValueError, "%s must be a C-contiguous float32 or float64 array", name);
        return -1;
    }
    buf->held = 1;
    *single = format_is(&buf->view, KIND_F32);
    if (!*single && !format_is(&buf->view, KIND_F64)) {
        PyErr_Format(PyExc_ValueError, "%s must have dtype float32 or float64", name);
        return -1;
    }
    return 0;
}

/* out = clip(values, low, high) in float64 (as numpy's minimum(maximum(value, low), high)); whether every value
 * is finite.  values: a buffer from get_real_buffer. */
static int clip_finite(const Buffer *values, int single, double low, double high, double *out) {
    int finite = 1;
    for (Py_ssize_t i = 0, n = count_of(values); i < n; i++) {
        const double value = single ? (double)((const float *)values->view.buf)[i]
                                    : ((const double *)values->view.buf)[i];
        finite &= isfinite(value) != 0;
        const double raised = value < low ? low : value;
        out[i] = raised > high ? high : raised;
    }
    return finite;
}

/* finite_clipped(values float32 or float64 (n,), low, high, out float64 (n,)) -> bool
 *
 * out = clip(values, low, high) as float64; False (out unspecified) if any value is NaN or infinite. */
static PyObject *finite_clipped(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (expect_arguments("finite_clipped", nargs, 4)) return NULL;
    double low, high;
    if (double_argument(args[1], &low) || double_argument(args[2], &high)) return NULL;
    Buffer b[2];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    if (get_buffer(args[3], &b[1], KIND_F64, 1, -1, "out")) goto done;
    const Py_ssize_t n = count_of(&b[1]);
    int single;
    if (get_real_buffer(args[0], &b[0], "values", &single)) goto done;
    if (count_of(&b[0]) != n) {
        PyErr_Format(PyExc_ValueError, "values must hold %zd values, got %zd", n, count_of(&b[0]));
        goto done;
    }
    result = PyBool_FromLong(clip_finite(&b[0], single, low, high, b[1].view.buf));
done:
    release_all(b, 2);
    return result;
}

/* ---------------------------------------------------------------- contacts */

/* pair_contacts(geom (n, 2) int32, efc_address (n,) int32, pos (n, 3) float64, dist (n,) float64,
 *               efc_force (nefc,) float64, side (ngeom,) int64,
 *               positions_out (n, 3), normal_out (n,), penetration_out (n,)) -> count
 *
 * The contacts between two geom sets (side[g]: bit 1 set a, bit 2 set b) that are active (efc_address >= 0),
 * in contact order, into the first `count` rows of the outputs: position [m], normal force efc_force[adr]
 * (the first row of an elliptic-cone contact) [N], penetration -dist [m].  The inputs are mjData's contact
 * fields as they are (strided views of the contact structs), or, where the MuJoCo calls are bound, the
 * MjData itself in their place: pair_contacts(data, side, positions_out, normal_out, penetration_out) reads
 * them in place. */
static PyObject *pair_contacts(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { GEOM, ADDRESS, POS, DIST, FORCE, SIDE, POS_OUT, NORMAL_OUT, PEN_OUT, NBUF };
    static const char *names[NBUF] = {"geom", "efc_address", "pos", "dist", "efc_force", "side",
                                      "positions_out", "normal_out", "penetration_out"};
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    PyObject *const *outputs;  /* side and the three outputs */
#ifdef VTWAM_MUJOCO_HEADERS
    if (nargs == NBUF - SIDE + 1 && is_mjdata(args[0])) {  /* (data, side, outputs): its contacts read in place */
        const mjData *d = mujoco_struct(args[0], mujoco_api.data_type, "data");
        if (!d) return NULL;
        contact_views(d, &b[GEOM], &b[ADDRESS], &b[POS], &b[DIST]);
        struct_field(&b[FORCE], d->efc_force, d->nefc, sizeof(mjtNum), 0, KIND_F64);
        outputs = args + 1;
    } else
#endif
    {
        if (expect_arguments("pair_contacts", nargs, NBUF)) return NULL;
        outputs = args + SIDE;
        if (get_strided(args[GEOM], &b[GEOM], KIND_I32, 2, -1, 2, names[GEOM])) goto done;
        const Py_ssize_t rows = b[GEOM].view.shape[0];
        if (get_strided(args[ADDRESS], &b[ADDRESS], KIND_I32, 1, rows, 0, names[ADDRESS])
            || get_strided(args[POS], &b[POS], KIND_F64, 2, rows, 3, names[POS])
            || get_strided(args[DIST], &b[DIST], KIND_F64, 1, rows, 0, names[DIST])
            || get_buffer(args[FORCE], &b[FORCE], KIND_F64, 0, -1, names[FORCE]))
            goto done;
    }
    const Py_ssize_t n = b[GEOM].view.shape[0];
    if (get_buffer(outputs[0], &b[SIDE], KIND_I64, 0, -1, names[SIDE])
        || get_buffer(outputs[1], &b[POS_OUT], KIND_F64, 1, 3 * n, names[POS_OUT])
        || get_buffer(outputs[2], &b[NORMAL_OUT], KIND_F64, 1, n, names[NORMAL_OUT])
        || get_buffer(outputs[3], &b[PEN_OUT], KIND_F64, 1, n, names[PEN_OUT]))
        goto done;
    const Py_ssize_t ngeom = count_of(&b[SIDE]), nefc = count_of(&b[FORCE]);
    const long long *side = b[SIDE].view.buf;
    const double *efc_force = b[FORCE].view.buf;
    double *positions = b[POS_OUT].view.buf, *normal = b[NORMAL_OUT].view.buf, *penetration = b[PEN_OUT].view.buf;
    Py_ssize_t count = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        int g[2];
        memcpy(&g[0], item_at(&b[GEOM], i, 0), sizeof(int));
        memcpy(&g[1], item_at(&b[GEOM], i, 1), sizeof(int));
        if (g[0] < 0 || g[0] >= ngeom || g[1] < 0 || g[1] >= ngeom) {
            PyErr_Format(PyExc_ValueError, "geom[%zd] = (%d, %d) is outside [0, %zd)", i, g[0], g[1], ngeom);
            goto done;
        }
        if ((side[g[0]] | side[g[1]]) != 3) continue;
        int adr;
        memcpy(&adr, item_at(&b[ADDRESS], i, 0), sizeof(int));
        if (adr < 0) continue;  /* excluded or inactive: no constraint, no force */
        if (adr >= nefc) {
            PyErr_Format(PyExc_ValueError, "efc_address[%zd] = %d is outside [-1, %zd)", i, adr, nefc);
            goto done;
        }
        for (int k = 0; k < 3; k++) memcpy(&positions[3 * count + k], item_at(&b[POS], i, k), sizeof(double));
        normal[count] = efc_force[adr];
        double dist;
        memcpy(&dist, item_at(&b[DIST], i, 0), sizeof(double));
        penetration[count] = -dist;
        count++;
    }
    result = PyLong_FromSsize_t(count);
done:
    release_all(b, NBUF);
    return result;
}

/* ------------------------------------------------------------ coverage cells */

/* cells_near(centres (N, 3), points (k, 3), done (N,) bool, new_out (N,) bool, radius_squared) -> count
 *
 * new_out[n] = the cell is not done and some point lies within the radius of its centre: squared distance
 * (dx*dx + dz*dz) + dy*dy < radius_squared, the order in which numpy's einsum("knd,knd->kn") sums the three
 * squares on this machine (so the decisions are the ones the numpy path made before it spelled the order
 * out).  Returns how many cells are new. */
static PyObject *cells_near(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { CENTRES, POINTS, DONE, NEW_OUT, NBUF };
    static const char *names[NBUF] = {"centres", "points", "done", "new_out"};
    if (expect_arguments("cells_near", nargs, NBUF + 1)) return NULL;
    double radius_squared;
    if (double_argument(args[NBUF], &radius_squared)) return NULL;
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    if (get_buffer(args[CENTRES], &b[CENTRES], KIND_F64, 0, -1, names[CENTRES])
        || get_buffer(args[POINTS], &b[POINTS], KIND_F64, 0, -1, names[POINTS]))
        goto done;
    if (count_of(&b[CENTRES]) % 3 != 0 || count_of(&b[POINTS]) % 3 != 0) {
        PyErr_SetString(PyExc_ValueError, "centres and points must hold (n, 3) values");
        goto done;
    }
    const Py_ssize_t cells = count_of(&b[CENTRES]) / 3, points = count_of(&b[POINTS]) / 3;
    if (get_buffer(args[DONE], &b[DONE], KIND_BOOL, 0, cells, names[DONE])
        || get_buffer(args[NEW_OUT], &b[NEW_OUT], KIND_BOOL, 1, cells, names[NEW_OUT]))
        goto done;
    const double *centre = b[CENTRES].view.buf, *point = b[POINTS].view.buf;
    const unsigned char *is_done = b[DONE].view.buf;
    unsigned char *is_new = b[NEW_OUT].view.buf;
    long count = 0;
    for (Py_ssize_t n = 0; n < cells; n++) {
        int near = 0;
        for (Py_ssize_t k = 0; k < points && !near; k++) {
            const double dx = centre[3 * n] - point[3 * k], dy = centre[3 * n + 1] - point[3 * k + 1];
            const double dz = centre[3 * n + 2] - point[3 * k + 2];
            near = (dx * dx + dz * dz) + dy * dy < radius_squared;
        }
        is_new[n] = near && !is_done[n];
        count += is_new[n];
    }
    result = PyLong_FromLong(count);
done:
    release_all(b, NBUF);
    return result;
}

/* ----------------------------------------------------------- proprioception */

/* proprio(site_xpos (nsite, 3), site_xmat (nsite, 9), qpos (nq,), finger_qpos_address (2,) int64,
 *         arm_qpos_address (n,) int64, out (10 + n,) float32, tcp_site) -> None
 *
 * out = [TCP position (3), the first two columns of the TCP rotation (6: R00 R10 R20 R01 R11 R21, the
 * indices vtwam_gym.control.ROTATION_6D_INDEX picks), gripper opening (the two finger joints summed), arm
 * joints (n)], each rounded to float32: VTWAMEnv.proprio's layout and numbers. */
static PyObject *proprio(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { XPOS, XMAT, QPOS, FINGERS, ARM, OUT, NBUF };
    static const char *names[NBUF] = {"site_xpos", "site_xmat", "qpos", "finger_qpos_address",
                                      "arm_qpos_address", "out"};
    if (expect_arguments("proprio", nargs, NBUF + 1)) return NULL;
    const Py_ssize_t tcp = PyLong_AsSsize_t(args[NBUF]);
    if (tcp == -1 && PyErr_Occurred()) return NULL;
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    if (get_buffer(args[XPOS], &b[XPOS], KIND_F64, 0, -1, names[XPOS])
        || get_buffer(args[XMAT], &b[XMAT], KIND_F64, 0, 3 * count_of(&b[XPOS]), names[XMAT])
        || get_buffer(args[QPOS], &b[QPOS], KIND_F64, 0, -1, names[QPOS])
        || get_buffer(args[FINGERS], &b[FINGERS], KIND_I64, 0, 2, names[FINGERS])
        || get_buffer(args[ARM], &b[ARM], KIND_I64, 0, -1, names[ARM])
        || get_buffer(args[OUT], &b[OUT], KIND_F32, 1, 10 + count_of(&b[ARM]), names[OUT]))
        goto done;
    if (count_of(&b[XPOS]) % 3 != 0 || tcp < 0 || tcp >= count_of(&b[XPOS]) / 3) {
        PyErr_Format(PyExc_ValueError, "tcp_site %zd is not a site of site_xpos (nsite, 3)", tcp);
        goto done;
    }
    if (indices_within(&b[FINGERS], count_of(&b[QPOS]), names[FINGERS])
        || indices_within(&b[ARM], count_of(&b[QPOS]), names[ARM]))
        goto done;
    const double *pos = (const double *)b[XPOS].view.buf + 3 * tcp, *mat = (const double *)b[XMAT].view.buf + 9 * tcp;
    const double *qpos = b[QPOS].view.buf;
    const long long *fingers = b[FINGERS].view.buf, *arm = b[ARM].view.buf;
    float *out = b[OUT].view.buf;
    static const int rotation_6d[6] = {0, 3, 6, 1, 4, 7};
    for (int i = 0; i < 3; i++) out[i] = (float)pos[i];
    for (int i = 0; i < 6; i++) out[3 + i] = (float)mat[rotation_6d[i]];
    out[9] = (float)(qpos[fingers[0]] + qpos[fingers[1]]);
    for (Py_ssize_t i = 0, n = count_of(&b[ARM]); i < n; i++) out[10 + i] = (float)qpos[arm[i]];
    result = Py_None;
    Py_INCREF(result);
done:
    release_all(b, NBUF);
    return result;
}

/* ------------------------------------------------- MuJoCo calls from C */

#ifdef VTWAM_MUJOCO_HEADERS
/* Raise MuJoCo's error, caught by on_mujoco_log, as mujoco.FatalError; or, where a Python callback's exception
 * made MuJoCo stop (the bindings' callbacks set it, then call mju_error), leave that exception, as the bindings
 * do. */
static void raise_mujoco_error(void) {
    if (!PyErr_Occurred()) PyErr_SetString(mujoco_api.fatal_error, mujoco_error_message);
}

/* The mjModel behind `model` and the mjData behind `data`, which must be made for that model or one of the same
 * sizes (MjData.model; a deep copy of an MjData copies its model too); 0, or -1 with an error set. */
static int model_and_data(PyObject *model, PyObject *data, const char *data_name, const mjModel **m, mjData **d) {
    static PyObject *model_attribute = NULL;
    *m = mujoco_struct(model, mujoco_api.model_type, "model");
    if (!*m) return -1;
    *d = mujoco_struct(data, mujoco_api.data_type, data_name);
    if (!*d) return -1;
    if (!model_attribute && !(model_attribute = PyUnicode_InternFromString("model"))) return -1;
    PyObject *own = PyObject_GetAttr(data, model_attribute);
    if (!own) return -1;
    int same = own == model;
    if (!same) {  /* another wrapper of the same mjModel, or a model of the same sizes (all before its options) */
        const mjModel *own_model = mujoco_struct(own, mujoco_api.model_type, "data.model");
        same = own_model && (own_model == *m || memcmp(own_model, *m, offsetof(mjModel, opt)) == 0);
        if (!own_model) {
            Py_DECREF(own);
            return -1;
        }
    }
    Py_DECREF(own);
    if (!same) {
        PyErr_Format(PyExc_ValueError, "%s was made for a model of other sizes than the one given", data_name);
        return -1;
    }
    return 0;
}

/* Whether every value is finite (none NaN or infinite). */
static int finite_values(const mjtNum *values, int n) {
    int finite = 1;
    for (int i = 0; i < n; i++) finite &= isfinite(values[i]) != 0;
    return finite;
}

static int divergence_warnings(const mjData *d) {
    return d->warning[mjWARN_BADQPOS].number + d->warning[mjWARN_BADQVEL].number
           + d->warning[mjWARN_BADQACC].number;
}

/* simulate(model, data, substeps) -> bool stable
 *
 * One control step's physics, as VTWAMEnv._simulate: substeps - 1 calls of mj_step with MuJoCo's sensors off
 * (mjDSBL_SENSOR set), then one with them on (the flag cleared); stable is False if MuJoCo's divergence warnings
 * (bad qpos, qvel or qacc) grew or qpos or qvel holds a NaN or infinity afterwards.  The GIL is released while
 * MuJoCo steps, as the bindings' mj_step releases it. */
static PyObject *simulate(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (expect_arguments("simulate", nargs, 3)) return NULL;
    const mjModel *m;
    mjData *d;
    if (model_and_data(args[0], args[1], "data", &m, &d)) return NULL;
    const long substeps = PyLong_AsLong(args[2]);
    if (substeps == -1 && PyErr_Occurred()) return NULL;
    if (substeps < 1) {
        PyErr_Format(PyExc_ValueError, "substeps must be at least 1, got %ld", substeps);
        return NULL;
    }
    mjModel *model = (mjModel *)m;  /* (the option flags are the model's, as the Python path sets them) */
    const int warnings_before = divergence_warnings(d);
    volatile int failed = 0;
    Py_BEGIN_ALLOW_THREADS
    GUARD_BEGIN(physics)
        model->opt.disableflags |= mjDSBL_SENSOR;
        for (long i = 0; i < substeps - 1; i++) mujoco_api.step(m, d);
        model->opt.disableflags &= ~mjDSBL_SENSOR;
        mujoco_api.step(m, d);
    GUARD_FAILED(physics)
        model->opt.disableflags &= ~mjDSBL_SENSOR;
        failed = 1;
    GUARD_END(physics)
    Py_END_ALLOW_THREADS
    if (failed) {
        raise_mujoco_error();
        return NULL;
    }
    const int stable = divergence_warnings(d) <= warnings_before && finite_values(d->qpos, m->nq)
                       && finite_values(d->qvel, m->nv);
    return PyBool_FromLong(stable);
}

/* arm_command(model, kin_data, action (7,) float32|float64, measured_pos (3,), qpos_address (n,), dof_index (n,),
 *             target_pos (3,), target_mat (3, 3), q (n,), rest_q (n,), q_low (n,), q_high (n,),
 *             workspace_low (3,), workspace_high (3,), pose_params (4,), ik_params (2,), jacobian (6, nv),
 *             target_pos_out (3,), target_mat_out (3, 3), q_out (n,), ctrl (>= n + 2,),
 *             site, iterations, gripper_actuator) -> bool
 *
 * A whole action of the environment in one call, the same numbers as VTWAMEnv._validate_action and
 * _apply_action: False (nothing written) if an entry of the action is NaN or infinite; else the action clipped
 * to [-1, 1] moves the commanded TCP pose (command_pose, with pose_params scaling it by the per-step limits)
 * into target_pos_out and target_mat_out, `iterations` IK iterations from q (each: the arm's joints into
 * kin_data's qpos, mj_kinematics, mj_comPos and mj_jacSite on kin_data, then ik_step) give q_out, and ctrl
 * receives q_out followed by the two fingers' target (1 - g) / 2 x stroke / 2 [m] (g: the clipped action's last
 * entry, stroke twice the upper control limit of actuator gripper_actuator).  kin_data is the controller's
 * private MjData (made for `model`); ctrl is the simulation's. */
static PyObject *arm_command(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { ACTION, MEASURED, QADR, DOF, TPOS, TMAT, Q, REST, QLOW, QHIGH, WLOW, WHIGH, POSE_PARAMS, IK_PARAMS,
           JAC, TPOS_OUT, TMAT_OUT, Q_OUT, CTRL, NBUF };
    static const char *names[NBUF] = {"action", "measured_pos", "qpos_address", "dof_index", "target_pos",
                                      "target_mat", "q", "rest_q", "q_low", "q_high", "workspace_low",
                                      "workspace_high", "pose_params", "ik_params", "jacobian", "target_pos_out",
                                      "target_mat_out", "q_out", "ctrl"};
    if (expect_arguments("arm_command", nargs, NBUF + 5)) return NULL;
    const mjModel *m;
    mjData *kin;
    if (model_and_data(args[0], args[1], "kin_data", &m, &kin)) return NULL;
    PyObject *const *arrays = args + 2;
    const long site = PyLong_AsLong(arrays[NBUF]), iterations = PyLong_AsLong(arrays[NBUF + 1]);
    const long gripper = PyLong_AsLong(arrays[NBUF + 2]);
    if ((site == -1 || iterations == -1 || gripper == -1) && PyErr_Occurred()) return NULL;
    if (site < 0 || site >= m->nsite || iterations < 1 || gripper < 0 || gripper >= m->nu) {
        PyErr_Format(PyExc_ValueError, "site %ld and gripper_actuator %ld must be the model's and iterations (%ld) at "
                     "least 1", site, gripper, iterations);
        return NULL;
    }
    /* the fingers' joint range: the stroke of both, as VTWAMEnv.gripper_target reads it at every step */
    const double gripper_stroke = m->actuator_ctrlrange[2 * gripper + 1] * 2;
    Buffer b[NBUF];
    memset(b, 0, sizeof(b));
    PyObject *result = NULL;
    volatile int failed = 0;
    int single;
    if (get_real_buffer(arrays[ACTION], &b[ACTION], names[ACTION], &single)) goto done;
    if (b[ACTION].view.ndim != 1 || b[ACTION].view.shape[0] != 7) {
        PyErr_SetString(PyExc_ValueError, "action must be 7 float32 or float64 values of shape (7,)");
        goto done;
    }
    if (get_buffer(arrays[QADR], &b[QADR], KIND_I64, 0, -1, names[QADR])) goto done;
    const Py_ssize_t joints = count_of(&b[QADR]);
    if (joints < 1 || joints > IK_MAX_JOINTS) {
        PyErr_Format(PyExc_ValueError, "qpos_address must hold 1 to %d joints, got %zd", IK_MAX_JOINTS, joints);
        goto done;
    }
    /* sizes: 0 for one value per joint, -2 for the Jacobian's 6 x nv, -1 for any */
    static const Py_ssize_t sizes[NBUF] = {7, 3, -1, 0, 3, 9, 0, 0, 0, 0, 3, 3, 4, 2, -2, 3, 9, 0, -1};
    for (int i = MEASURED; i < NBUF; i++) {
        if (i == QADR) continue;
        const Py_ssize_t size = sizes[i] == 0 ? joints : sizes[i] == -2 ? 6 * (Py_ssize_t)m->nv : sizes[i];
        if (get_buffer(arrays[i], &b[i], i == DOF ? KIND_I64 : KIND_F64, i >= JAC, size, names[i])) goto done;
    }
    if (count_of(&b[CTRL]) < joints + 2) {
        PyErr_Format(PyExc_ValueError, "ctrl must hold at least %zd values", joints + 2);
        goto done;
    }
    if (indices_within(&b[QADR], m->nq, names[QADR]) || indices_within(&b[DOF], m->nv, names[DOF])) goto done;

    double action[7];
    if (!clip_finite(&b[ACTION], single, -1.0, 1.0, action)) {
        result = Py_False;
        Py_INCREF(result);
        goto done;
    }
    double *pos = b[TPOS_OUT].view.buf, *mat = b[TMAT_OUT].view.buf, *q_out = b[Q_OUT].view.buf;
    memmove(pos, b[TPOS].view.buf, 3 * sizeof(double));  /* (an output may be its input) */
    memmove(mat, b[TMAT].view.buf, 9 * sizeof(double));
    move_pose(pos, mat, action, action + 3, b[MEASURED].view.buf, b[WLOW].view.buf, b[WHIGH].view.buf,
              b[POSE_PARAMS].view.buf);
    const long long *qadr = b[QADR].view.buf, *dof = b[DOF].view.buf;
    double *jacobian = b[JAC].view.buf, q[IK_MAX_JOINTS];
    memcpy(q, b[Q].view.buf, joints * sizeof(double));
    GUARD_BEGIN(kinematics)
        for (long it = 0; it < iterations && !failed; it++) {
            for (Py_ssize_t j = 0; j < joints; j++) kin->qpos[qadr[j]] = q[j];
            mujoco_api.kinematics(m, kin);
            mujoco_api.com_pos(m, kin);  /* the Jacobian needs cdof */
            mujoco_api.jac_site(m, kin, jacobian, jacobian + 3 * m->nv, (int)site);
            if (ik_iteration(jacobian, m->nv, dof, (int)joints, pos, kin->site_xpos + 3 * site, mat,
                             kin->site_xmat + 9 * site, q, b[REST].view.buf, b[QLOW].view.buf, b[QHIGH].view.buf,
                             b[IK_PARAMS].view.buf, q_out))
                failed = 1;
            memcpy(q, q_out, joints * sizeof(double));
        }
    GUARD_FAILED(kinematics)
        failed = 2;
    GUARD_END(kinematics)
    if (failed) {
        if (failed == 2) raise_mujoco_error();
        goto done;
    }
    double *ctrl = b[CTRL].view.buf;
    memcpy(ctrl, q_out, joints * sizeof(double));
    const double finger = (1.0 - action[6]) / 2.0 * gripper_stroke / 2.0;
    ctrl[joints] = ctrl[joints + 1] = finger;
    result = Py_True;
    Py_INCREF(result);
done:
    release_all(b, NBUF);
    return result;
}
/* xense_read(model, data, geom_weld, geom_shape, plate_geoms, plate_reach, vertices, raw_depth_out,
 *            contact_address, frame_sites, basis_r, basis_c, spectral_filter, params,
 *            deformation_out, force_out, wrench_out [, observation_out]) -> None
 *
 * taxel_depths into raw_depth_out, then xense_measure from it, in one call on the model's and data's own
 * fields (the contacts, geom_size, geom_xpos and geom_xmat, sensordata, site_xpos and site_xmat read in place):
 * the same numbers as the two kernels on their views (see XensePads.measure). */
static PyObject *xense_read(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    enum { MODEL, DATA, WELD, SHAPE, PLATES, REACH, VERTICES, RAW_DEPTH, CONTACT, SITES, BASIS_R, BASIS_C, FILTER,
           PARAMS, DEFORMATION, FORCE, WRENCH, OBSERVATION, NARGS };
    if (nargs != NARGS && nargs != NARGS - 1) {
        PyErr_Format(PyExc_TypeError, "xense_read takes %d or %d arguments, got %zd", NARGS - 1, NARGS, nargs);
        return NULL;
    }
    const mjModel *m;
    mjData *d;
    if (model_and_data(args[MODEL], args[DATA], "data", &m, &d)) return NULL;
    Buffer taxel[TD_NBUF], xense[XM_NBUF];
    memset(taxel, 0, sizeof(taxel));
    memset(xense, 0, sizeof(xense));
    PyObject *const taxel_objs[TD_NBUF] = {NULL, args[WELD], args[SHAPE], NULL, NULL, NULL, args[PLATES],
                                           args[REACH], args[VERTICES], args[RAW_DEPTH]};
    PyObject *const xense_objs[XM_NBUF] = {
        NULL, args[RAW_DEPTH], NULL, NULL, args[CONTACT], args[SITES], args[BASIS_R], args[BASIS_C], args[FILTER],
        args[PARAMS], args[DEFORMATION], args[FORCE], args[WRENCH], nargs == NARGS ? args[OBSERVATION] : NULL};
    contact_views(d, &taxel[TD_CONTACT], NULL, NULL, NULL);
    struct_field(&taxel[TD_SIZE], m->geom_size, m->ngeom, 3 * sizeof(mjtNum), 3, KIND_F64);
    struct_field(&taxel[TD_XPOS], d->geom_xpos, m->ngeom, 3 * sizeof(mjtNum), 3, KIND_F64);
    struct_field(&taxel[TD_XMAT], d->geom_xmat, m->ngeom, 9 * sizeof(mjtNum), 9, KIND_F64);
    struct_field(&xense[XM_SENSORDATA], d->sensordata, m->nsensordata, sizeof(mjtNum), 0, KIND_F64);
    struct_field(&xense[XM_XPOS], d->site_xpos, m->nsite, 3 * sizeof(mjtNum), 3, KIND_F64);
    struct_field(&xense[XM_XMAT], d->site_xmat, m->nsite, 9 * sizeof(mjtNum), 9, KIND_F64);
    PyObject *result = NULL;
    if (!taxel_buffers(taxel_objs, taxel) && !xense_buffers(xense_objs, xense) && !taxel_compute(taxel)
        && !xense_compute(xense)) {
        result = Py_None;
        Py_INCREF(result);
    }
    release_all(taxel, TD_NBUF);
    release_all(xense, XM_NBUF);
    return result;
}
#endif  /* VTWAM_MUJOCO_HEADERS */

/* ------------------------------------------------------------------ module */

static PyMethodDef methods[] = {
    {"xense_measure", (PyCFunction)(void (*)(void))xense_measure, METH_FASTCALL,
     "The sim Xense model of every pad in one pass (see vtwam_gym.sensors.xense.XensePads)."},
    {"taxel_depths", (PyCFunction)(void (*)(void))taxel_depths, METH_FASTCALL,
     "The penetration depth at every taxel of the pads' plates (see vtwam_gym.sensors.indentation)."},
    {"command_pose", (PyCFunction)(void (*)(void))command_pose, METH_FASTCALL,
     "Move a commanded TCP pose by a delta (see vtwam_gym.control.CartesianController.command_within_limits)."},
    {"contact_taxels", (PyCFunction)(void (*)(void))contact_taxels, METH_FASTCALL,
     "The most taxels of one pad with dz above a threshold (see vtwam_gym.sensors.xense.in_contact)."},
    {"finite_clipped", (PyCFunction)(void (*)(void))finite_clipped, METH_FASTCALL,
     "Clip float32/float64 values into a float64 output; False if any is not finite."},
    {"pair_contacts", (PyCFunction)(void (*)(void))pair_contacts, METH_FASTCALL,
     "The active contacts between two geom sets (see vtwam_gym.scene.ContactPair.read)."},
    {"cells_near", (PyCFunction)(void (*)(void))cells_near, METH_FASTCALL,
     "The coverage cells that points newly reach (see vtwam_gym.env.CoverageCells.mark_near)."},
    {"proprio", (PyCFunction)(void (*)(void))proprio, METH_FASTCALL,
     "The proprioception vector (see vtwam_gym.env.VTWAMEnv.proprio)."},
    {"ik_step", (PyCFunction)(void (*)(void))ik_step, METH_FASTCALL,
     "One damped-least-squares IK iteration (see vtwam_gym.control.CartesianController.solve_ik)."},
#ifdef VTWAM_MUJOCO_HEADERS
    {"bind_mujoco", (PyCFunction)(void (*)(void))bind_mujoco, METH_FASTCALL,
     "Bind the MuJoCo functions the MuJoCo-calling kernels use (see vtwam_gym.numerics.MUJOCO_CALLS)."},
    {"simulate", (PyCFunction)(void (*)(void))simulate, METH_FASTCALL,
     "One control step's physics substeps (see vtwam_gym.env.VTWAMEnv._simulate)."},
    {"xense_read", (PyCFunction)(void (*)(void))xense_read, METH_FASTCALL,
     "The taxel depths and the sim Xense model on an MjData in one call (see vtwam_gym.sensors.xense.XensePads)."},
    {"arm_command", (PyCFunction)(void (*)(void))arm_command, METH_FASTCALL,
     "An action into the actuators' targets (see vtwam_gym.control.CartesianController.command_action_native)."},
#endif
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "vtwam_gym._kernels",
    .m_doc = "Compiled per-control-step kernels of vtwam_gym.",
    .m_size = -1,
    .m_methods = methods,
};

PyMODINIT_FUNC PyInit__kernels(void) { return PyModule_Create(&module); }
