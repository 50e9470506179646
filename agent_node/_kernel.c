/* agent_node._kernel: the compiled learner step (see agent_node/kernel.py for the interface
 * and for the summation orders it reproduces).
 *
 * Plain C with the CPython C API; arrays arrive through the buffer protocol (numpy arrays,
 * torch tensors' .numpy() views), so the build needs no numpy headers. The per-row work in
 * _kernel_body.h is compiled once per instruction set (AVX-512, AVX2+FMA, baseline; the K = 32
 * loops hand-vectorised in _kernel_avx512.h and _kernel_avx2.h) and the fastest one the CPU has
 * is picked at import; all give the same bits (IEEE operations and fused multiply-adds only, -ffp-contract=off;
 * the baseline build's multiply-add in software where the CPU has none, kth_fma_exact). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <time.h>

#include "_kernel_math.h" /* its shared part, outside the target regions */

#define KTH_K 32   /* replay minibatch */
#define KTH_H 36   /* hidden units */
#define KTH_A 5    /* actions */
#define KTH_MAXD 64

/* The entry points' version: raised whenever one is added or changes its arguments, and equal to
 * agent_node/kernel.py's ABI, which refuses a build of another version (a tree updated without a rebuild). */
#define KTH_ABI 4

typedef struct {
    float *w1, *b1, *w2, *b2, *w3, *b3;
} Net;

/* Ask the cache for data rows index[from .. to - 1] of row_len floats (a hint: no effect on any result). */
static inline void kth_prefetch_rows(const float *data, int row_len, const int64_t *index, int from, int to) {
    if (index == NULL) return;
    for (int k = from; k < to; k++) {
        const char *row = (const char *)(data + index[k] * (ptrdiff_t)row_len);
        for (int off = 0; off < row_len * (int)sizeof(float); off += 64) __builtin_prefetch(row + off);
        __builtin_prefetch(row + row_len * sizeof(float) - 1);
    }
}

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define KTH_X86 1
#include <immintrin.h> /* outside the target regions: each intrinsic carries its own target */
#pragma GCC push_options
#pragma GCC target("avx512f,avx512vl,avx512dq,avx2,fma")
#define KTH_SUFFIX avx512
#define KTH_FMAF fmaf
#define KTH_AVX512 1
#include "_kernel_math.h"
#include "_kernel_avx512.h"
#include "_kernel_body.h"
#undef KTH_AVX512
#undef KTH_FMAF
#undef KTH_SUFFIX
#pragma GCC pop_options
#pragma GCC push_options
#pragma GCC target("avx2,fma")
#define KTH_SUFFIX avx2
#define KTH_FMAF fmaf
#define KTH_AVX2 1
#include "_kernel_math.h"
#include "_kernel_avx2.h"
#include "_kernel_body.h"
#undef KTH_AVX2
#undef KTH_FMAF
#undef KTH_SUFFIX
#pragma GCC pop_options
#endif
#define KTH_SUFFIX generic
#if defined(KTH_X86) && !defined(__FMA__)
#define KTH_FMAF kth_fma_exact /* baseline x86-64 has no FMA instruction */
#else
#define KTH_FMAF fmaf
#endif
#include "_kernel_math.h"
#include "_kernel_body.h"
#undef KTH_FMAF
#undef KTH_SUFFIX

typedef int (*update32_fn)(Net *, const Net *, int, const float *, int, const int64_t *, float, float,
                           const int64_t *);
typedef int (*update1_fn)(Net *, const Net *, int, const float *, float, float);
typedef void (*forward1_fn)(const Net *, int, const float *, float *, float *, float *);
typedef void (*map_fn)(const float *, float *, ptrdiff_t, int);
typedef void (*fma_fn)(const float *, const float *, const float *, float *, ptrdiff_t);

/* One build's entry points. */
typedef struct {
    const char *name;
    update32_fn update32;
    update1_fn update1;
    forward1_fn forward1;
    map_fn map;
    fma_fn fma;
} Isa;

static const Isa ISA_GENERIC = {"generic", update32_generic, update1_generic, forward1_generic, map_n_generic,
                                 fma_n_generic};
#ifdef KTH_X86
static const Isa ISA_AVX2 = {"avx2", update32_avx2, update1_avx2, forward1_avx2, map_n_avx2, fma_n_avx2};
static const Isa ISA_AVX512 = {"avx512", update32_avx512, update1_avx512, forward1_avx512, map_n_avx512, fma_n_avx512};
#endif
static Isa isa = {"generic", update32_generic, update1_generic, forward1_generic, map_n_generic, fma_n_generic};

/* ---------------------------------------------------------------- buffers */

typedef struct {
    Py_buffer view;
    int held;
} Buf;

static void release(Buf *bufs, int n) {
    for (int i = 0; i < n; i++)
        if (bufs[i].held) {
            PyBuffer_Release(&bufs[i].view);
            bufs[i].held = 0;
        }
}

/* A C-contiguous buffer of items of `itemsize` bytes and numpy kind `kind` ('f' float32, 'd' float64, 'i' int,
 * 'b' bool). */
static int get(PyObject *obj, Buf *buf, Py_ssize_t itemsize, char kind, int writable, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &buf->view, flags) < 0) {
        PyErr_Format(PyExc_TypeError, "%s: a C-contiguous%s array is needed", name, writable ? " writable" : "");
        return -1;
    }
    buf->held = 1;
    const char *f = buf->view.format ? buf->view.format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    int ok = buf->view.itemsize == itemsize &&
             ((kind == 'f' && *f == 'f') || (kind == 'd' && *f == 'd') ||
              (kind == 'i' && strchr("lqLQ", *f) != NULL) ||
              (kind == 'b' && strchr("?bB", *f) != NULL));
    if (!ok) {
        PyErr_Format(PyExc_TypeError, "%s: expected %s items, got format '%s'", name,
                     kind == 'f' ? "float32" : kind == 'd' ? "float64" : kind == 'i' ? "int64" : "bool", buf->view.format);
        return -1;
    }
    return 0;
}

static Py_ssize_t count(const Buf *b) { return b->view.len / b->view.itemsize; }

/* Six parameter buffers (w1, b1, w2, b2, w3, b3) of a batch of B networks; sets B and D. */
static int get_net(PyObject *seq, Buf *bufs, int writable, const char *name, Py_ssize_t *batch, Py_ssize_t *dim) {
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) != 6) {
        PyErr_Format(PyExc_TypeError, "%s: a tuple of the 6 parameter arrays is needed", name);
        return -1;
    }
    for (int i = 0; i < 6; i++)
        if (get(PyTuple_GET_ITEM(seq, i), &bufs[i], 4, 'f', writable, name) < 0) return -1;
    Py_ssize_t b = count(&bufs[1]) / KTH_H;
    if (b < 1 || count(&bufs[1]) != b * KTH_H || count(&bufs[2]) != b * KTH_H * KTH_H ||
        count(&bufs[3]) != b * KTH_H || count(&bufs[4]) != b * KTH_H * KTH_A || count(&bufs[5]) != b * KTH_A ||
        count(&bufs[0]) % (b * KTH_H) != 0) {
        PyErr_Format(PyExc_ValueError, "%s: parameter shapes are not those of a %d-%d-%d network batch", name,
                     KTH_H, KTH_H, KTH_A);
        return -1;
    }
    Py_ssize_t d = count(&bufs[0]) / (b * KTH_H);
    if (d < 1 || d > KTH_MAXD) {
        PyErr_Format(PyExc_ValueError, "%s: input size %zd outside 1..%d", name, d, KTH_MAXD);
        return -1;
    }
    if ((*batch >= 0 && b != *batch) || (*dim >= 0 && d != *dim)) {
        PyErr_Format(PyExc_ValueError, "%s: %zd networks of input %zd, expected %zd of %zd", name, b, d, *batch, *dim);
        return -1;
    }
    *batch = b;
    *dim = d;
    return 0;
}

static Net net_row(Buf *bufs, Py_ssize_t r, Py_ssize_t d) {
    Net n;
    n.w1 = (float *)bufs[0].view.buf + r * d * KTH_H;
    n.b1 = (float *)bufs[1].view.buf + r * KTH_H;
    n.w2 = (float *)bufs[2].view.buf + r * KTH_H * KTH_H;
    n.b2 = (float *)bufs[3].view.buf + r * KTH_H;
    n.w3 = (float *)bufs[4].view.buf + r * KTH_H * KTH_A;
    n.b3 = (float *)bufs[5].view.buf + r * KTH_A;
    return n;
}

static void copy_row(Buf *dst, Buf *src, Py_ssize_t r) {
    for (int i = 0; i < 6; i++) {
        Py_ssize_t per = count(&src[i]) / (count(&src[1]) / KTH_H);
        memcpy((float *)dst[i].view.buf + r * per, (float *)src[i].view.buf + r * per, sizeof(float) * per);
    }
}

/* ---------------------------------------------------------------- entry points */

PyDoc_STRVAR(update_doc,
"update(online, target, data, index, rows, lr, gamma, sync)\n\n"
"One SGD step, in place, for each network rows[i] of `online` on the transitions\n"
"data[index[i, :]] (K = index.shape[1] = 32 for a replay minibatch, 1 for an online step),\n"
"with learning rate lr[i]; afterwards online row rows[i] is copied to target where sync[i].");

static PyObject *py_update(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 8) {
        PyErr_SetString(PyExc_TypeError, "update() takes 8 arguments");
        return NULL;
    }
    Buf on[6] = {0}, tg[6] = {0}, other[4] = {0};
    Buf *data = &other[0], *index = &other[1], *rows = &other[2], *lr = &other[3];
    Buf sync = {0};
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1;
    double gamma = PyFloat_AsDouble(args[6]);
    if (gamma == -1.0 && PyErr_Occurred()) goto done;
    if (get_net(args[0], on, 1, "online", &b, &d) < 0 || get_net(args[1], tg, 1, "target", &b, &d) < 0) goto done;
    if (get(args[2], data, 4, 'f', 0, "data") < 0 || get(args[3], index, 8, 'i', 0, "index") < 0 ||
        get(args[4], rows, 8, 'i', 0, "rows") < 0 || get(args[5], lr, 4, 'f', 0, "lr") < 0 ||
        get(args[7], &sync, 1, 'b', 0, "sync") < 0)
        goto done;
    Py_ssize_t n = count(rows), row_len = 2 * d + 8;
    if (data->view.ndim != 2 || data->view.shape[1] != row_len) {
        PyErr_Format(PyExc_ValueError, "data: rows of %zd floats expected", row_len);
        goto done;
    }
    if (index->view.ndim != 2 || index->view.shape[0] != n || (index->view.shape[1] != KTH_K && index->view.shape[1] != 1)) {
        PyErr_Format(PyExc_ValueError, "index: shape (%zd, %d) or (%zd, 1) expected", n, KTH_K, n);
        goto done;
    }
    if (count(lr) != n || count(&sync) != n) {
        PyErr_SetString(PyExc_ValueError, "lr and sync need one entry per row");
        goto done;
    }
    const int k = (int)index->view.shape[1];
    const int64_t *ix = (const int64_t *)index->view.buf, *rw = (const int64_t *)rows->view.buf;
    const Py_ssize_t n_data = data->view.shape[0];
    for (Py_ssize_t i = 0; i < n * k; i++)
        if (ix[i] < 0 || ix[i] >= n_data) {
            PyErr_SetString(PyExc_IndexError, "index: a transition index outside data");
            goto done;
        }
    for (Py_ssize_t i = 0; i < n; i++)
        if (rw[i] < 0 || rw[i] >= b) {
            PyErr_SetString(PyExc_IndexError, "rows: a network index outside the batch");
            goto done;
        }
    const float *dp = (const float *)data->view.buf, *lp = (const float *)lr->view.buf;
    const unsigned char *sp = (const unsigned char *)sync.view.buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n && !bad; i++) {
        Net o = net_row(on, rw[i], d), t = net_row(tg, rw[i], d);
        if (k == KTH_K)
            bad = isa.update32(&o, &t, (int)d, dp, (int)row_len, ix + i * k, lp[i], (float)gamma, NULL);
        else
            bad = isa.update1(&o, &t, (int)d, dp + ix[i] * row_len, lp[i], (float)gamma);
        if (!bad && sp[i]) copy_row(tg, on, rw[i]);
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "data: an action outside 0..4");
        goto done;
    }
    result = Py_NewRef(Py_None);
done:
    release(on, 6);
    release(tg, 6);
    release(other, 4);
    release(&sync, 1);
    return result;
}

PyDoc_STRVAR(forward_doc,
"forward(net, rows, x, out)\n\n"
"Q-values out[i] (5 floats) of observation x[i] by network rows[i] of `net` (one row each).");

static PyObject *py_forward(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "forward() takes 4 arguments");
        return NULL;
    }
    Buf net[6] = {0}, other[3] = {0};
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1;
    if (get_net(args[0], net, 0, "net", &b, &d) < 0 || get(args[1], &other[0], 8, 'i', 0, "rows") < 0 ||
        get(args[2], &other[1], 4, 'f', 0, "x") < 0 || get(args[3], &other[2], 4, 'f', 1, "out") < 0)
        goto done;
    Py_ssize_t n = count(&other[0]);
    if (count(&other[1]) != n * d || count(&other[2]) != n * KTH_A) {
        PyErr_Format(PyExc_ValueError, "x and out: (%zd, %zd) and (%zd, %d) expected", n, d, n, KTH_A);
        goto done;
    }
    const int64_t *rw = (const int64_t *)other[0].view.buf;
    for (Py_ssize_t i = 0; i < n; i++)
        if (rw[i] < 0 || rw[i] >= b) {
            PyErr_SetString(PyExc_IndexError, "rows: a network index outside the batch");
            goto done;
        }
    const float *x = (const float *)other[1].view.buf;
    float *q = (float *)other[2].view.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < n; i++) {
        float h1[KTH_H], h2[KTH_H];
        Net r = net_row(net, rw[i], d);
        isa.forward1(&r, (int)d, x + i * d, h1, h2, q + i * KTH_A);
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    release(net, 6);
    release(other, 3);
    return result;
}

/* ---------------------------------------------------------------- the step around the update
 * The learner's per-step numpy work, row by row in one call each (agent_node/learner.py keeps the
 * numpy version beside it: the torch path runs that one, and the tests compare the two). */

/* policy.greedy for one row: the first largest of q over the feasible actions (np.argmax: the
 * first NaN wins), 0 when none is feasible. */
static int64_t greedy_row(const float *q, const unsigned char *mask) {
    float v[KTH_A];
    for (int a = 0; a < KTH_A; a++) v[a] = mask[a] ? q[a] : -INFINITY;
    int64_t best = 0;
    if (v[0] != v[0]) return 0;
    for (int a = 1; a < KTH_A; a++) {
        if (v[a] != v[a]) return a;
        if (v[a] > v[best]) best = a;
    }
    return best;
}

/* policy.random_feasible for one row: the floor(u * k)-th of the k feasible actions, 0 with none. */
static int64_t random_feasible_row(const unsigned char *mask, double u) {
    int64_t n = 0;
    for (int a = 0; a < KTH_A; a++) n += mask[a] != 0;
    if (n == 0) return 0;
    int64_t pick = (int64_t)floor(u * (double)n);
    if (pick > n - 1) pick = n - 1;
    for (int a = 0; a < KTH_A; a++)
        if (mask[a] && pick-- == 0) return a;
    return 0;
}

PyDoc_STRVAR(act_doc,
"act(net, obs, mask, active, u, eps, max_q, q, action, new_max_q, significance)\n\n"
"BatchedLearner.decide for every row b: q[b] = Q(obs[b], .) by network b; action[b] epsilon-greedy over\n"
"mask[b] (explore when u[b, 0] < eps, the random feasible action by u[b, 1]); new_max_q[b] =\n"
"max(max_q[b], Q of it) where active[b], else max_q[b]; significance[b] = Q of it / new_max_q[b] (0 where\n"
"that is not > 0).");

static PyObject *py_act(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "act() takes 11 arguments");
        return NULL;
    }
    Buf net[6] = {0}, o[9] = {0};
    Buf *obs = &o[0], *mask = &o[1], *active = &o[2], *u = &o[3], *max_q = &o[4], *q = &o[5], *action = &o[6],
        *new_max = &o[7], *sig = &o[8];
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1;
    double eps = PyFloat_AsDouble(args[5]);
    if (eps == -1.0 && PyErr_Occurred()) goto done;
    if (get_net(args[0], net, 0, "net", &b, &d) < 0 || get(args[1], obs, 4, 'f', 0, "obs") < 0 ||
        get(args[2], mask, 1, 'b', 0, "mask") < 0 || get(args[3], active, 1, 'b', 0, "active") < 0 ||
        get(args[4], u, 8, 'd', 0, "u") < 0 || get(args[6], max_q, 8, 'd', 0, "max_q") < 0 ||
        get(args[7], q, 4, 'f', 1, "q") < 0 || get(args[8], action, 8, 'i', 1, "action") < 0 ||
        get(args[9], new_max, 8, 'd', 1, "new_max_q") < 0 || get(args[10], sig, 8, 'd', 1, "significance") < 0)
        goto done;
    if (count(obs) != b * d || count(mask) != b * KTH_A || count(active) != b || count(u) != 2 * b ||
        count(max_q) != b || count(q) != b * KTH_A || count(action) != b || count(new_max) != b || count(sig) != b) {
        PyErr_Format(PyExc_ValueError, "act: arrays of %zd rows (obs of %zd) expected", b, d);
        goto done;
    }
    const float *x = (const float *)obs->view.buf;
    const unsigned char *m = (const unsigned char *)mask->view.buf, *on = (const unsigned char *)active->view.buf;
    const double *uu = (const double *)u->view.buf, *mq = (const double *)max_q->view.buf;
    float *qq = (float *)q->view.buf;
    int64_t *aa = (int64_t *)action->view.buf;
    double *nm = (double *)new_max->view.buf, *ss = (double *)sig->view.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < b; i++) {
        float h1[KTH_H], h2[KTH_H];
        Net r = net_row(net, i, d);
        float *qi = qq + i * KTH_A;
        isa.forward1(&r, (int)d, x + i * d, h1, h2, qi);
        const unsigned char *mi = m + i * KTH_A;
        const int64_t a = uu[2 * i] < eps ? random_feasible_row(mi, uu[2 * i + 1]) : greedy_row(qi, mi);
        aa[i] = a;
        const double q_own = (double)qi[a];
        const double top = on[i] ? (q_own > mq[i] || q_own != q_own ? q_own : mq[i]) : mq[i];
        nm[i] = top;
        ss[i] = top > 0.0 ? q_own / top : 0.0;
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    release(net, 6);
    release(o, 9);
    return result;
}

PyDoc_STRVAR(kt_answer_doc,
"kt_answer(net, obs, mask, asking, successes, significance, max_q, agents, n, gives, action, l, h)\n\n"
"SweepEngine._answers for the KT rule (KTAdvice.answer): for every row i with asking[i], every other row j\n"
"of its seed (rows (i // n) * n ..., n agents each) answers the query about obs[i]: Q_j(obs[i], .) by\n"
"network j, a = greedy over mask[i], h_j = Q_j(a) / max(max_q[j], Q_j(a)) (0 where that is not > 0);\n"
"column agents[j] of row i gets gives = successes[i] < successes[j] and significance[i] < h_j, action a,\n"
"l = successes[j] and h = h_j. Every other entry of the (B, n) outputs is 0 (no answer).");

static PyObject *py_kt_answer(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "kt_answer() takes 13 arguments");
        return NULL;
    }
    Buf net[6] = {0}, o[11] = {0};
    Buf *obs = &o[0], *mask = &o[1], *asking = &o[2], *succ = &o[3], *sig = &o[4], *max_q = &o[5], *agents = &o[6],
        *gives = &o[7], *action = &o[8], *l_out = &o[9], *h_out = &o[10];
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1;
    const long n = PyLong_AsLong(args[8]);
    if (n == -1 && PyErr_Occurred()) goto done;
    if (get_net(args[0], net, 0, "net", &b, &d) < 0 || get(args[1], obs, 4, 'f', 0, "obs") < 0 ||
        get(args[2], mask, 1, 'b', 0, "mask") < 0 || get(args[3], asking, 1, 'b', 0, "asking") < 0 ||
        get(args[4], succ, 8, 'i', 0, "successes") < 0 || get(args[5], sig, 8, 'd', 0, "significance") < 0 ||
        get(args[6], max_q, 8, 'd', 0, "max_q") < 0 || get(args[7], agents, 8, 'i', 0, "agents") < 0 ||
        get(args[9], gives, 1, 'b', 1, "gives") < 0 || get(args[10], action, 8, 'i', 1, "action") < 0 ||
        get(args[11], l_out, 8, 'i', 1, "l") < 0 || get(args[12], h_out, 8, 'd', 1, "h") < 0)
        goto done;
    if (n < 1 || b % n != 0 || count(obs) != b * d || count(mask) != b * KTH_A || count(asking) != b ||
        count(succ) != b || count(sig) != b || count(max_q) != b || count(agents) != b || count(gives) != b * n ||
        count(action) != b * n || count(l_out) != b * n || count(h_out) != b * n) {
        PyErr_Format(PyExc_ValueError, "kt_answer: arrays of %zd rows of seeds of n agents (obs of %zd) expected", b, d);
        goto done;
    }
    const int64_t *ag = (const int64_t *)agents->view.buf;
    for (Py_ssize_t i = 0; i < b; i++)
        if (ag[i] < 0 || ag[i] >= n) {
            PyErr_SetString(PyExc_IndexError, "agents: an agent id outside 0 .. n - 1");
            goto done;
        }
    const float *x = (const float *)obs->view.buf;
    const unsigned char *m = (const unsigned char *)mask->view.buf, *ask = (const unsigned char *)asking->view.buf;
    const int64_t *l = (const int64_t *)succ->view.buf;
    const double *hi = (const double *)sig->view.buf, *mq = (const double *)max_q->view.buf;
    unsigned char *gv = (unsigned char *)gives->view.buf;
    int64_t *act = (int64_t *)action->view.buf, *lo = (int64_t *)l_out->view.buf;
    double *ho = (double *)h_out->view.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < b; i++) {
        for (Py_ssize_t k = i * n; k < (i + 1) * n; k++) {
            gv[k] = 0;
            act[k] = lo[k] = 0;
            ho[k] = 0.0;
        }
        if (!ask[i]) continue;
        for (Py_ssize_t j = (i / n) * n; j < (i / n + 1) * n; j++) {
            if (j == i) continue;
            float h1[KTH_H], h2[KTH_H], q[KTH_A];
            Net r = net_row(net, j, d);
            isa.forward1(&r, (int)d, x + i * d, h1, h2, q);
            const int64_t a = greedy_row(q, m + i * KTH_A);
            const double q_a = (double)q[a];
            const double top = q_a > mq[j] || q_a != q_a ? q_a : mq[j];  /* np.maximum: NaN wins */
            const double h_j = top > 0.0 ? q_a / top : 0.0;
            const Py_ssize_t k = i * n + ag[j];
            gv[k] = l[i] < l[j] && hi[i] < h_j;
            act[k] = a;
            lo[k] = l[j];
            ho[k] = h_j;
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    release(net, 6);
    release(o, 11);
    return result;
}

PyDoc_STRVAR(kt_adopt_doc,
"kt_adopt(gives, action, l, h, own, mask, u, p, executed)\n\n"
"KTAdvice.adopt for every row b of (B, K) answers gathered per advisee: the column k of the largest\n"
"l[b, k] * h[b, k] among those with gives[b, k] (the first of equals, Eq. 15) gives executed[b] =\n"
"action[b, k], else own[b]; with draws u (B, 2) (eTL's mutation; None: no mutation) an adopted advice\n"
"becomes the random feasible action of mask[b] by u[b, 1] where u[b, 0] < p.");

static PyObject *py_kt_adopt(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 9) {
        PyErr_SetString(PyExc_TypeError, "kt_adopt() takes 9 arguments");
        return NULL;
    }
    Buf o[8] = {0};
    Buf *gives = &o[0], *action = &o[1], *l = &o[2], *h = &o[3], *own = &o[4], *mask = &o[5], *u = &o[6],
        *executed = &o[7];
    PyObject *result = NULL;
    const double p = PyFloat_AsDouble(args[7]);
    if (p == -1.0 && PyErr_Occurred()) goto done;
    const int mutate = args[6] != Py_None;
    if (get(args[0], gives, 1, 'b', 0, "gives") < 0 || get(args[1], action, 8, 'i', 0, "action") < 0 ||
        get(args[2], l, 8, 'i', 0, "l") < 0 || get(args[3], h, 8, 'd', 0, "h") < 0 ||
        get(args[4], own, 8, 'i', 0, "own") < 0 || get(args[5], mask, 1, 'b', 0, "mask") < 0 ||
        (mutate && get(args[6], u, 8, 'd', 0, "u") < 0) || get(args[8], executed, 8, 'i', 1, "executed") < 0)
        goto done;
    const Py_ssize_t b = count(own);
    const Py_ssize_t k = b ? count(gives) / b : 0;
    if (k < 1 || count(gives) != b * k || count(action) != b * k || count(l) != b * k || count(h) != b * k ||
        count(mask) != b * KTH_A || (mutate && count(u) != 2 * b) || count(executed) != b) {
        PyErr_Format(PyExc_ValueError, "kt_adopt: (%zd, K) answers, (%zd,) actions and (%zd, 5) masks expected", b, b,
                     b);
        goto done;
    }
    const unsigned char *gv = (const unsigned char *)gives->view.buf, *m = (const unsigned char *)mask->view.buf;
    const int64_t *ac = (const int64_t *)action->view.buf, *lj = (const int64_t *)l->view.buf,
                  *mine = (const int64_t *)own->view.buf;
    const double *hj = (const double *)h->view.buf, *uu = mutate ? (const double *)u->view.buf : NULL;
    int64_t *ex = (int64_t *)executed->view.buf;
    for (Py_ssize_t i = 0; i < b; i++) {
        /* transfer.rank_advice: np.argmax over where(gives, l * h, -inf) (the first largest, a NaN first) */
        Py_ssize_t arg = 0;
        double mx = 0.0;
        int any = 0;
        for (Py_ssize_t c = 0; c < k; c++) {
            const Py_ssize_t at = i * k + c;
            const double score = gv[at] ? (double)lj[at] * hj[at] : -INFINITY;
            any |= gv[at];
            if (c == 0) {
                mx = score;
            } else if (mx == mx && !(score <= mx)) {
                mx = score;
                arg = c;
            }
        }
        int64_t a = any ? ac[i * k + arg] : mine[i];
        if (mutate && any && uu[2 * i] < p) a = random_feasible_row(m + i * KTH_A, uu[2 * i + 1]);
        ex[i] = a;
    }
    result = Py_NewRef(Py_None);
done:
    release(o, 8);
    return result;
}

/* ---------------------------------------------------------------- transitions and replay stores */

/* One step's transitions of b rows, as six buffers in Transitions' order. */
enum { TR_OBS, TR_NOBS, TR_ACTION, TR_REWARD, TR_NMASK, TR_TERM, TR_N };

/* args[first .. first + 5] (obs, next_obs, action, reward, next_mask, terminal) into tr, checked as b rows of
 * observations of *d floats (*d < 0: taken from obs, and set). */
static int get_transitions(PyObject *const *args, Py_ssize_t first, Py_ssize_t b, Buf *tr, Py_ssize_t *d,
                           const char *name) {
    if (get(args[first], &tr[TR_OBS], 4, 'f', 0, "obs") < 0 ||
        get(args[first + 1], &tr[TR_NOBS], 4, 'f', 0, "next_obs") < 0 ||
        get(args[first + 2], &tr[TR_ACTION], 8, 'i', 0, "action") < 0 ||
        get(args[first + 3], &tr[TR_REWARD], 4, 'f', 0, "reward") < 0 ||
        get(args[first + 4], &tr[TR_NMASK], 1, 'b', 0, "next_mask") < 0 ||
        get(args[first + 5], &tr[TR_TERM], 1, 'b', 0, "terminal") < 0)
        return -1;
    if (*d < 0) *d = b ? count(&tr[TR_OBS]) / b : 0;
    if (count(&tr[TR_OBS]) != b * *d || count(&tr[TR_NOBS]) != b * *d || count(&tr[TR_ACTION]) != b ||
        count(&tr[TR_REWARD]) != b || count(&tr[TR_NMASK]) != b * KTH_A || count(&tr[TR_TERM]) != b) {
        PyErr_Format(PyExc_ValueError, "%s: %zd transitions (obs of %zd) expected", name, b, *d);
        return -1;
    }
    return 0;
}

/* Transitions.pack of transition src into dst (a data row of 2d + 8 floats). */
static void pack(float *dst, const Buf *tr, Py_ssize_t d, Py_ssize_t src) {
    const unsigned char *nm = (const unsigned char *)tr[TR_NMASK].view.buf;
    memcpy(dst, (const float *)tr[TR_OBS].view.buf + src * d, sizeof(float) * d);
    memcpy(dst + d, (const float *)tr[TR_NOBS].view.buf + src * d, sizeof(float) * d);
    dst[2 * d] = (float)((const int64_t *)tr[TR_ACTION].view.buf)[src];
    dst[2 * d + 1] = ((const float *)tr[TR_REWARD].view.buf)[src];
    for (int a = 0; a < KTH_A; a++) dst[2 * d + 2 + a] = nm[src * KTH_A + a] ? 1.0f : 0.0f;
    dst[2 * d + 7] = ((const unsigned char *)tr[TR_TERM].view.buf)[src] ? 1.0f : 0.0f;
}

/* ReplayBuffer's rings: data rows, size and ptr. */
enum { RG_DATA, RG_SIZE, RG_PTR, RG_N };

/* args[0] data, args[1] capacity, args[2] size, args[3] ptr into rg, checked as b rings of *cap rows of 2d + 8
 * floats with every ptr inside; sets *cap. */
static int get_rings(PyObject *const *args, Py_ssize_t b, Py_ssize_t d, Buf *rg, Py_ssize_t *cap, const char *name) {
    *cap = PyLong_AsSsize_t(args[1]);
    if (*cap == -1 && PyErr_Occurred()) return -1;
    if (get(args[0], &rg[RG_DATA], 4, 'f', 1, "data") < 0 || get(args[2], &rg[RG_SIZE], 8, 'i', 1, "size") < 0 ||
        get(args[3], &rg[RG_PTR], 8, 'i', 1, "ptr") < 0)
        return -1;
    const Py_buffer *data = &rg[RG_DATA].view;
    if (*cap < 1 || data->ndim != 2 || data->shape[0] != b * *cap || data->shape[1] != 2 * d + 8 ||
        count(&rg[RG_SIZE]) != b || count(&rg[RG_PTR]) != b) {
        PyErr_Format(PyExc_ValueError, "%s: %zd buffers of %zd, rows of %zd floats, expected", name, b, *cap,
                     2 * d + 8);
        return -1;
    }
    const int64_t *pt = (const int64_t *)rg[RG_PTR].view.buf;
    for (Py_ssize_t i = 0; i < b; i++)
        if (pt[i] < 0 || pt[i] >= *cap) {
            PyErr_SetString(PyExc_IndexError, "ptr: a position outside the buffer");
            return -1;
        }
    return 0;
}

/* Transition src packed into ring i's next row; the ring moves on one row. */
static void push(Buf *rg, Py_ssize_t cap, const Buf *tr, Py_ssize_t d, Py_ssize_t i, Py_ssize_t src) {
    int64_t *sz = (int64_t *)rg[RG_SIZE].view.buf, *pt = (int64_t *)rg[RG_PTR].view.buf;
    pack((float *)rg[RG_DATA].view.buf + (i * cap + pt[i]) * (2 * d + 8), tr, d, src);
    pt[i] = (pt[i] + 1) % cap;
    sz[i] = sz[i] + 1 < cap ? sz[i] + 1 : cap;
}

PyDoc_STRVAR(store_doc,
"store(data, capacity, size, ptr, rows, obs, next_obs, action, reward, next_mask, terminal)\n\n"
"ReplayBuffer.add: for every b with rows[b], transition b packed as Transitions.pack into\n"
"data[b * capacity + ptr[b]]; then ptr[b] = (ptr[b] + 1) % capacity, size[b] = min(size[b] + 1, capacity).");

static PyObject *py_store(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "store() takes 11 arguments");
        return NULL;
    }
    Buf rg[RG_N] = {0}, tr[TR_N] = {0}, rows = {0};
    PyObject *result = NULL;
    Py_ssize_t cap, d = -1;
    if (get(args[4], &rows, 1, 'b', 0, "rows") < 0 || get_transitions(args, 5, count(&rows), tr, &d, "store") < 0 ||
        get_rings(args, count(&rows), d, rg, &cap, "store") < 0)
        goto done;
    const unsigned char *on = (const unsigned char *)rows.view.buf;
    for (Py_ssize_t i = 0; i < count(&rows); i++)
        if (on[i]) push(rg, cap, tr, d, i, i);
    result = Py_NewRef(Py_None);
done:
    release(rg, RG_N);
    release(tr, TR_N);
    release(&rows, 1);
    return result;
}

PyDoc_STRVAR(store_peers_doc,
"store_peers(data, capacity, size, ptr, acted, shared, n, obs, next_obs, action, reward, next_mask, terminal, q,\n"
"            q_slots)\n\n"
"BatchedLearner.end_step's stores and Eq. 12 slots for the sweep engine's wiring (rows of seeds of n agents,\n"
"agent ids in row order): buffer b takes its own transition b where acted[b] (as store), then, by sender id\n"
"j, the transition of row s = (b // n) * n + j where s != b and shared[s], with q_slots[b, j] = q[s].");

static PyObject *py_store_peers(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 15) {
        PyErr_SetString(PyExc_TypeError, "store_peers() takes 15 arguments");
        return NULL;
    }
    Buf rg[RG_N] = {0}, tr[TR_N] = {0}, o[4] = {0};
    Buf *acted = &o[0], *shared = &o[1], *q = &o[2], *slots = &o[3];
    PyObject *result = NULL;
    Py_ssize_t cap, d = -1;
    const Py_ssize_t n = PyLong_AsSsize_t(args[6]);
    if (n == -1 && PyErr_Occurred()) goto done;
    if (get(args[4], acted, 1, 'b', 0, "acted") < 0 ||
        get_transitions(args, 7, count(acted), tr, &d, "store_peers") < 0 ||
        get_rings(args, count(acted), d, rg, &cap, "store_peers") < 0 ||
        get(args[5], shared, 1, 'b', 0, "shared") < 0 || get(args[13], q, 8, 'd', 0, "q") < 0 ||
        get(args[14], slots, 8, 'd', 1, "q_slots") < 0)
        goto done;
    const Py_ssize_t b = count(acted);
    if (n < 1 || b % n != 0 || count(shared) != b || count(q) != b || count(slots) != b * n) {
        PyErr_Format(PyExc_ValueError, "store_peers: %zd rows as seeds of %zd agents (shared, q, q_slots) expected",
                     b, n);
        goto done;
    }
    const unsigned char *ac = (const unsigned char *)acted->view.buf, *sh = (const unsigned char *)shared->view.buf;
    const double *qq = (const double *)q->view.buf;
    double *qs = (double *)slots->view.buf;
    for (Py_ssize_t i = 0; i < b; i++) {
        if (ac[i]) push(rg, cap, tr, d, i, i);
        for (Py_ssize_t j = 0; j < n; j++) {  /* then the senders, by id */
            const Py_ssize_t src = (i / n) * n + j;
            if (src == i || !sh[src]) continue;
            push(rg, cap, tr, d, i, src);
            qs[i * n + j] = qq[src];
        }
    }
    result = Py_NewRef(Py_None);
done:
    release(rg, RG_N);
    release(tr, TR_N);
    release(o, 4);
    return result;
}

/* The first row i >= from that learns (acted, at least K stored), its K draws' data rows in index; b if none.
 * Sets *bad on a draw outside [0, 1). */
static Py_ssize_t learn_draws(const unsigned char *ac, const int64_t *sz, const double *uu, Py_ssize_t b,
                              Py_ssize_t cap, Py_ssize_t from, int64_t *index, int *bad) {
    for (Py_ssize_t i = from; i < b; i++) {
        if (!ac[i] || sz[i] < KTH_K) continue;
        for (int j = 0; j < KTH_K; j++) {
            const int64_t e = (int64_t)floor(uu[i * KTH_K + j] * (double)sz[i]);
            *bad |= e < 0 || e >= sz[i];
            index[j] = i * cap + e;
        }
        return i;
    }
    return b;
}

PyDoc_STRVAR(learn_doc,
"learn(online, target, data, capacity, size, acted, u, tau, lr, gamma, target_sync) -> rows learnt\n\n"
"BatchedLearner._learn from a replay store: every b with acted[b] and size[b] >= 32 takes one SGD step\n"
"(as update) on data[b * capacity + floor(u[b, k] * size[b])], k < 32, at rate lr[b]; tau[b] += 1, and\n"
"the online network b is copied to the target where tau[b] % target_sync == 0.");

static PyObject *py_learn(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "learn() takes 11 arguments");
        return NULL;
    }
    Buf on[6] = {0}, tg[6] = {0}, o[6] = {0};
    Buf *data = &o[0], *size = &o[1], *acted = &o[2], *u = &o[3], *tau = &o[4], *lr = &o[5];
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1, learnt = 0;
    const Py_ssize_t cap = PyLong_AsSsize_t(args[3]);
    if (cap == -1 && PyErr_Occurred()) goto done;
    const double gamma = PyFloat_AsDouble(args[9]);
    if (gamma == -1.0 && PyErr_Occurred()) goto done;
    const long sync_every = PyLong_AsLong(args[10]);
    if (sync_every == -1 && PyErr_Occurred()) goto done;
    if (get_net(args[0], on, 1, "online", &b, &d) < 0 || get_net(args[1], tg, 1, "target", &b, &d) < 0 ||
        get(args[2], data, 4, 'f', 0, "data") < 0 || get(args[4], size, 8, 'i', 0, "size") < 0 ||
        get(args[5], acted, 1, 'b', 0, "acted") < 0 || get(args[6], u, 8, 'd', 0, "u") < 0 ||
        get(args[7], tau, 8, 'i', 1, "tau") < 0 || get(args[8], lr, 4, 'f', 0, "lr") < 0)
        goto done;
    const Py_ssize_t row_len = 2 * d + 8;
    if (cap < 1 || sync_every < 1 || data->view.ndim != 2 || data->view.shape[0] != b * cap ||
        data->view.shape[1] != row_len || count(size) != b || count(acted) != b || count(u) != b * KTH_K ||
        count(tau) != b || count(lr) != b) {
        PyErr_Format(PyExc_ValueError, "learn: %zd networks, buffers of %zd rows of %zd floats, (%zd, %d) draws "
                     "expected", b, cap, row_len, b, KTH_K);
        goto done;
    }
    const int64_t *sz = (const int64_t *)size->view.buf;
    const unsigned char *ac = (const unsigned char *)acted->view.buf;
    for (Py_ssize_t i = 0; i < b; i++)
        if (sz[i] < 0 || sz[i] > cap) {
            PyErr_SetString(PyExc_IndexError, "size: a buffer size outside 0..capacity");
            goto done;
        }
    const double *uu = (const double *)u->view.buf;
    const float *dp = (const float *)data->view.buf, *lp = (const float *)lr->view.buf;
    int64_t *tp = (int64_t *)tau->view.buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    int64_t draws[2][KTH_K];
    int bad_draw = 0;
    Py_ssize_t next = learn_draws(ac, sz, uu, b, cap, 0, draws[0], &bad_draw);
    for (int cur = 0; next < b; cur ^= 1) {
        const Py_ssize_t i = next;
        const int64_t *index = draws[cur];
        if (bad_draw) {
            bad = 1;
            break;
        }
        /* the next learning row's minibatch is drawn now and its rows fetched while this one learns */
        next = learn_draws(ac, sz, uu, b, cap, i + 1, draws[cur ^ 1], &bad_draw);
        Net onr = net_row(on, i, d), tgr = net_row(tg, i, d);
        bad = isa.update32(&onr, &tgr, (int)d, dp, (int)row_len, index, lp[i], (float)gamma,
                           next < b && !bad_draw ? draws[cur ^ 1] : NULL);
        if (bad) break;
        tp[i] += 1;
        if (tp[i] % sync_every == 0) copy_row(tg, on, i);
        learnt++;
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "u outside [0, 1) or data: an action outside 0..4");
        goto done;
    }
    result = PyLong_FromSsize_t(learnt);
done:
    release(on, 6);
    release(tg, 6);
    release(o, 6);
    return result;
}

PyDoc_STRVAR(learn_online_doc,
"learn_online(online, target, obs, next_obs, action, reward, next_mask, terminal, acted, tau, lr, gamma,\n"
"             target_sync) -> rows learnt\n\n"
"BatchedLearner._learn without a store (Eq. 21): every b with acted[b] takes one SGD step (as update, K = 1)\n"
"on its own transition b, packed as Transitions.pack, at rate lr; tau[b] += 1, and the online network b is\n"
"copied to the target where tau[b] % target_sync == 0.");

static PyObject *py_learn_online(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "learn_online() takes 13 arguments");
        return NULL;
    }
    Buf on[6] = {0}, tg[6] = {0}, tr[TR_N] = {0}, o[2] = {0};
    Buf *acted = &o[0], *tau = &o[1];
    PyObject *result = NULL;
    Py_ssize_t b = -1, d = -1, learnt = 0;
    const double lr = PyFloat_AsDouble(args[10]);
    if (lr == -1.0 && PyErr_Occurred()) goto done;
    const double gamma = PyFloat_AsDouble(args[11]);
    if (gamma == -1.0 && PyErr_Occurred()) goto done;
    const long sync_every = PyLong_AsLong(args[12]);
    if (sync_every == -1 && PyErr_Occurred()) goto done;
    if (get_net(args[0], on, 1, "online", &b, &d) < 0 || get_net(args[1], tg, 1, "target", &b, &d) < 0 ||
        get_transitions(args, 2, b, tr, &d, "learn_online") < 0 || get(args[8], acted, 1, 'b', 0, "acted") < 0 ||
        get(args[9], tau, 8, 'i', 1, "tau") < 0)
        goto done;
    if (sync_every < 1 || count(acted) != b || count(tau) != b) {
        PyErr_Format(PyExc_ValueError, "learn_online: %zd networks and transitions (obs of %zd) expected", b, d);
        goto done;
    }
    const unsigned char *on_ = (const unsigned char *)acted->view.buf;
    int64_t *tp = (int64_t *)tau->view.buf;
    int bad = 0;
    Py_BEGIN_ALLOW_THREADS
    float row[2 * KTH_MAXD + 8];
    for (Py_ssize_t i = 0; i < b && !bad; i++) {
        if (!on_[i]) continue;
        pack(row, tr, d, i);
        Net onr = net_row(on, i, d), tgr = net_row(tg, i, d);
        bad = isa.update1(&onr, &tgr, (int)d, row, (float)lr, (float)gamma);
        if (bad) break;
        tp[i] += 1;
        if (tp[i] % sync_every == 0) copy_row(tg, on, i);
        learnt++;
    }
    Py_END_ALLOW_THREADS
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "action: an action outside 0..4");
        goto done;
    }
    result = PyLong_FromSsize_t(learnt);
done:
    release(on, 6);
    release(tg, 6);
    release(tr, TR_N);
    release(o, 2);
    return result;
}

/* protocol/keyed_random.py's splitmix64 finaliser. */
static inline uint64_t kth_mix(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

PyDoc_STRVAR(uniforms_doc,
"uniforms(seeds, agents, episode, purpose, out)\n\n"
"protocol.keyed_random.uniforms(seeds[None, :], agents[None, :], episode, arange(T)[:, None], purpose, C)\n"
"into out (T, B, C) float64: the keyed draws of steps 0 .. T - 1 of B (seed, agent) keys.");

static PyObject *py_uniforms(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "uniforms() takes 5 arguments");
        return NULL;
    }
    Buf o[3] = {0};
    Buf *seeds = &o[0], *agents = &o[1], *out = &o[2];
    PyObject *result = NULL;
    const long long episode = PyLong_AsLongLong(args[2]);
    if (episode == -1 && PyErr_Occurred()) goto done;
    const long long purpose = PyLong_AsLongLong(args[3]);
    if (purpose == -1 && PyErr_Occurred()) goto done;
    if (get(args[0], seeds, 8, 'i', 0, "seeds") < 0 || get(args[1], agents, 8, 'i', 0, "agents") < 0 ||
        get(args[4], out, 8, 'd', 1, "out") < 0)
        goto done;
    const Py_ssize_t b = count(seeds);
    if (out->view.ndim != 3 || out->view.shape[1] != b || count(agents) != b) {
        PyErr_Format(PyExc_ValueError, "uniforms: out (T, %zd, C) and %zd agents expected", b, b);
        goto done;
    }
    const Py_ssize_t t_n = out->view.shape[0], c_n = out->view.shape[2];
    const int64_t *sd = (const int64_t *)seeds->view.buf, *ag = (const int64_t *)agents->view.buf;
    double *u = (double *)out->view.buf;
    const uint64_t golden = 0x9E3779B97F4A7C15ULL;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < b; i++) {
        uint64_t h = kth_mix((uint64_t)sd[i] + golden);
        h = kth_mix(h ^ ((uint64_t)ag[i] + golden));
        h = kth_mix(h ^ ((uint64_t)episode + golden));
        for (Py_ssize_t t = 0; t < t_n; t++) {
            uint64_t k = kth_mix(h ^ ((uint64_t)t + golden));
            k = kth_mix(k ^ ((uint64_t)purpose + golden));
            double *dst = u + (t * b + i) * c_n;
            for (Py_ssize_t c = 0; c < c_n; c++)
                dst[c] = (double)(kth_mix(k + (uint64_t)(c + 1) * golden) >> 11) * (1.0 / 9007199254740992.0);
        }
    }
    Py_END_ALLOW_THREADS
    result = Py_NewRef(Py_None);
done:
    release(o, 3);
    return result;
}

PyDoc_STRVAR(exp_doc, "expf(x, out)\n\nnumpy's float32 exp of x into out, by the build in use (for the tests).");
PyDoc_STRVAR(sigmoid_doc, "sigmoid(x, out)\n\nThe learner's float32 sigmoid 1 / (1 + exp(-x)) of x into out, by the build in use "
             "(for the tests).");

static PyObject *map_into(PyObject *const *args, Py_ssize_t nargs, int sigmoid) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "expects 2 arguments (x, out)");
        return NULL;
    }
    Buf bufs[2] = {0};
    PyObject *result = NULL;
    if (get(args[0], &bufs[0], 4, 'f', 0, "x") < 0 || get(args[1], &bufs[1], 4, 'f', 1, "out") < 0) goto done;
    if (count(&bufs[0]) != count(&bufs[1])) {
        PyErr_SetString(PyExc_ValueError, "x and out differ in size");
        goto done;
    }
    isa.map((const float *)bufs[0].view.buf, (float *)bufs[1].view.buf, count(&bufs[0]), sigmoid);
    result = Py_NewRef(Py_None);
done:
    release(bufs, 2);
    return result;
}

PyDoc_STRVAR(fma_doc, "fma(a, b, c, out)\n\na * b + c rounded once (float32 fmaf) into out, by the build in use "
             "(for the tests).");

static PyObject *py_fma(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "expects 4 arguments (a, b, c, out)");
        return NULL;
    }
    static const char *const names[4] = {"a", "b", "c", "out"};
    Buf bufs[4] = {0};
    PyObject *result = NULL;
    for (int i = 0; i < 4; i++)
        if (get(args[i], &bufs[i], 4, 'f', i == 3, names[i]) < 0) goto done;
    for (int i = 1; i < 4; i++)
        if (count(&bufs[i]) != count(&bufs[0])) {
            PyErr_SetString(PyExc_ValueError, "a, b, c and out differ in size");
            goto done;
        }
    isa.fma((const float *)bufs[0].view.buf, (const float *)bufs[1].view.buf, (const float *)bufs[2].view.buf,
            (float *)bufs[3].view.buf, count(&bufs[0]));
    result = Py_NewRef(Py_None);
done:
    release(bufs, 4);
    return result;
}

static PyObject *py_expf(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    return map_into(args, nargs, 0);
}

static PyObject *py_sigmoid(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    return map_into(args, nargs, 1);
}

#include "_kernel_mnt.h"

/* ---------------------------------------------------------------- CPU accounting (kth bench) */

static int counting = 0;
static long long counted_ns = 0;

static long long thread_ns(void) {
#ifdef CLOCK_THREAD_CPUTIME_ID
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
#else
    return 0;
#endif
}

/* name_counted: the entry point `name`, its thread CPU time added to counted_ns while counting. */
#define KTH_COUNTED(name)                                                                        \
    static PyObject *name##_counted(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {  \
        if (!counting) return name(self, args, nargs);                                           \
        const long long t0 = thread_ns();                                                        \
        PyObject *r = name(self, args, nargs);                                                   \
        counted_ns += thread_ns() - t0;                                                          \
        return r;                                                                                \
    }
KTH_COUNTED(py_update)
KTH_COUNTED(py_forward)
KTH_COUNTED(py_act)
KTH_COUNTED(py_kt_answer)
KTH_COUNTED(py_store)
KTH_COUNTED(py_store_peers)
KTH_COUNTED(py_learn)
KTH_COUNTED(py_uniforms)
KTH_COUNTED(py_learn_online)
KTH_COUNTED(py_kt_adopt)
KTH_COUNTED(py_mnt_step)
KTH_COUNTED(py_mnt_observe)

PyDoc_STRVAR(count_doc, "count_cpu(on)\n\nFrom now on add (on) or not the thread CPU time of every call of update, forward, act,\n"
             "kt_answer, kt_adopt, store, store_peers, learn, learn_online, uniforms, mnt_step and mnt_observe to\n"
             "cpu_ns() (for kth bench; Linux).");

static PyObject *py_count_cpu(PyObject *self, PyObject *arg) {
    (void)self;
    const int on = PyObject_IsTrue(arg);
    if (on < 0) return NULL;
    counting = on;
    return Py_NewRef(Py_None);
}

PyDoc_STRVAR(cpu_doc, "cpu_ns()\n\nThread CPU nanoseconds counted inside the kernel's calls (see count_cpu).");

static PyObject *py_cpu_ns(PyObject *self, PyObject *unused) {
    (void)self;
    (void)unused;
    return PyLong_FromLongLong(counted_ns);
}

PyDoc_STRVAR(isa_doc, "use_isa(name)\n\nRun the build for `name` ('avx512', 'avx2', 'generic'), for tests; the CPU must have it.");

static PyObject *py_use_isa(PyObject *self, PyObject *arg) {
    (void)self;
    const char *name = PyUnicode_AsUTF8(arg);
    if (name == NULL) return NULL;
    if (strcmp(name, "generic") == 0) {
        isa = ISA_GENERIC;
#ifdef KTH_X86
    } else if (strcmp(name, "avx2") == 0 && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) {
        isa = ISA_AVX2;
    } else if (strcmp(name, "avx512") == 0 && __builtin_cpu_supports("avx512f") &&
               __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("avx512dq")) {
        isa = ISA_AVX512;
#endif
    } else {
        PyErr_Format(PyExc_ValueError, "instruction set %s is not available here", name);
        return NULL;
    }
    return Py_NewRef(Py_None);
}

static PyMethodDef methods[] = {
    {"use_isa", py_use_isa, METH_O, isa_doc},
    {"count_cpu", py_count_cpu, METH_O, count_doc},
    {"cpu_ns", py_cpu_ns, METH_NOARGS, cpu_doc},
    {"update", (PyCFunction)(void (*)(void))py_update_counted, METH_FASTCALL, update_doc},
    {"forward", (PyCFunction)(void (*)(void))py_forward_counted, METH_FASTCALL, forward_doc},
    {"act", (PyCFunction)(void (*)(void))py_act_counted, METH_FASTCALL, act_doc},
    {"kt_answer", (PyCFunction)(void (*)(void))py_kt_answer_counted, METH_FASTCALL, kt_answer_doc},
    {"store", (PyCFunction)(void (*)(void))py_store_counted, METH_FASTCALL, store_doc},
    {"store_peers", (PyCFunction)(void (*)(void))py_store_peers_counted, METH_FASTCALL, store_peers_doc},
    {"learn", (PyCFunction)(void (*)(void))py_learn_counted, METH_FASTCALL, learn_doc},
    {"uniforms", (PyCFunction)(void (*)(void))py_uniforms_counted, METH_FASTCALL, uniforms_doc},
    {"learn_online", (PyCFunction)(void (*)(void))py_learn_online_counted, METH_FASTCALL, learn_online_doc},
    {"kt_adopt", (PyCFunction)(void (*)(void))py_kt_adopt_counted, METH_FASTCALL, kt_adopt_doc},
    {"mnt_step", (PyCFunction)(void (*)(void))py_mnt_step_counted, METH_FASTCALL, mnt_step_doc},
    {"mnt_observe", (PyCFunction)(void (*)(void))py_mnt_observe_counted, METH_FASTCALL, mnt_observe_doc},
    {"expf", (PyCFunction)(void (*)(void))py_expf, METH_FASTCALL, exp_doc},
    {"sigmoid", (PyCFunction)(void (*)(void))py_sigmoid, METH_FASTCALL, sigmoid_doc},
    {"fma", (PyCFunction)(void (*)(void))py_fma, METH_FASTCALL, fma_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_kernel", "The compiled learner step.", -1, methods};

PyMODINIT_FUNC PyInit__kernel(void) {
#ifdef KTH_X86
    __builtin_cpu_init();
    if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") &&
        __builtin_cpu_supports("avx512dq"))
        isa = ISA_AVX512;
    else if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma"))
        isa = ISA_AVX2;
#endif
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddStringConstant(m, "BEST_ISA", isa.name) < 0 || PyModule_AddIntConstant(m, "HIDDEN", KTH_H) < 0 ||
        PyModule_AddIntConstant(m, "BATCH", KTH_K) < 0 || PyModule_AddIntConstant(m, "MAX_INPUT", KTH_MAXD) < 0 ||
        PyModule_AddIntConstant(m, "ABI", KTH_ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
