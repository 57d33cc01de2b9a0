/*
 * net/_rounds.c -- a lockstep round's messages as blocks of floats (CPython extension
 * nhfleet.net._rounds; the Python interface and reference: nhfleet.net.wire.bundle_rows and
 * nhfleet.net.wire.pack_samples).
 *
 * A lockstep agent's grant brings ~100 deliveries a round and its answer carries ~25
 * samples. Decoded into objects (a structure, two tuples and their floats each) or built
 * of them (a map of seven vectors each), they cost more of the agent's CPU than the
 * physics, on the cold caches of a fleet's processes taking turns. rows() reads a grant in
 * one pass into rows of doubles that the compiled round takes as they are; samples() packs
 * a round's samples from its rows of doubles.
 *
 * rows() reads only the canonical layout, the one the emulator packs (Bundle.spliced of
 * DeliveryPacker items): a map of v, kind, robot, t, tick, d in that order, each delivery a
 * map of robot, seq, t, td, z, zdot, hist and optionally q, tw in that order, every float a
 * float64, every vector of 5 of them. Anything else (another order, a float32, a missing
 * or extra field, trailing bytes) is "not canonical": the caller decodes it the general
 * way (msgspec, with its checks and its messages). Within the layout it checks what that
 * way checks: the version, the kind, the robot, every float finite. So a payload is either
 * taken here with the values the general way would give, or left to it.
 *
 * samples() writes the bytes msgspec writes for the agent's sample maps (the same keys in
 * the same order, floats as float64, integers in their shortest form), byte for byte.
 *
 * The emulator's side (nhfleet.net.wire.state_rows and pack_deliveries): state_rows() reads
 * a round's ``states`` in the agent's own layout (samples()' maps), with the checks of the
 * general reading (version, kind, every sample's robot, seq consecutive, every float
 * finite), into rows of doubles; deliveries() packs a receiver's deliveries of those rows
 * over a link of constant delay, byte for byte as DeliveryPacker.packed.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdint.h>
#include <string.h>

/* the columns of a row: link index (-1: a sender not among the links), td, t, seq, z, zdot */
#define ROW 14

typedef struct {
    const unsigned char *p, *end;
} Rd;

static int take(Rd *r, Py_ssize_t n, const unsigned char **out)
{
    if (r->end - r->p < n)
        return -1;
    *out = r->p;
    r->p += n;
    return 0;
}

static uint64_t be(const unsigned char *b, int n)
{
    uint64_t v = 0;
    for (int i = 0; i < n; ++i)
        v = (v << 8) | b[i];
    return v;
}

/* a key: the fixstr ``s`` exactly */
static int key(Rd *r, const char *s)
{
    size_t n = strlen(s);
    const unsigned char *b;
    if (take(r, 1 + (Py_ssize_t)n, &b) < 0 || b[0] != (0xa0 | n) || memcmp(b + 1, s, n) != 0)
        return -1;
    return 0;
}

/* any msgpack integer that fits in 64 bits signed */
static int integer(Rd *r, int64_t *v)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0)
        return -1;
    unsigned c = b[0];
    if (c <= 0x7f) {
        *v = (int64_t)c;
        return 0;
    }
    if (c >= 0xe0) {
        *v = (int64_t)(int8_t)c;
        return 0;
    }
    int n;
    switch (c) {
    case 0xcc: case 0xd0: n = 1; break;
    case 0xcd: case 0xd1: n = 2; break;
    case 0xce: case 0xd2: n = 4; break;
    case 0xcf: case 0xd3: n = 8; break;
    default: return -1;
    }
    if (take(r, n, &b) < 0)
        return -1;
    uint64_t u = be(b, n);
    if (c >= 0xd0) { /* signed: sign-extend */
        int shift = 64 - 8 * n;
        *v = shift ? (int64_t)(u << shift) >> shift : (int64_t)u;
    } else {
        if (u > (uint64_t)INT64_MAX)
            return -1;
        *v = (int64_t)u;
    }
    return 0;
}

/* a finite float64 */
static int float64(Rd *r, double *v)
{
    const unsigned char *b;
    if (take(r, 9, &b) < 0 || b[0] != 0xcb)
        return -1;
    uint64_t u = be(b + 1, 8);
    memcpy(v, &u, sizeof *v);
    return isfinite(*v) ? 0 : -1;
}

/* an array of n finite float64 into v */
static int vecn(Rd *r, int n, double *v)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0 || b[0] != (0x90 | n))
        return -1;
    for (int i = 0; i < n; ++i)
        if (float64(r, v + i) < 0)
            return -1;
    return 0;
}

static int vec5(Rd *r, double *v)
{
    return vecn(r, 5, v);
}

static int boolean(Rd *r, int *v)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0 || (b[0] != 0xc2 && b[0] != 0xc3))
        return -1;
    *v = b[0] == 0xc3;
    return 0;
}

static int array_len(Rd *r, Py_ssize_t *n)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0)
        return -1;
    if ((b[0] & 0xf0) == 0x90) {
        *n = b[0] & 0x0f;
        return 0;
    }
    int w = b[0] == 0xdc ? 2 : b[0] == 0xdd ? 4 : 0;
    if (!w || take(r, w, &b) < 0)
        return -1;
    *n = (Py_ssize_t)be(b, w);
    return 0;
}

/* a payload's head as its packer writes it: a map of ``fields`` fields, then v = ``version``,
   kind = ``kind``, robot = ``robot`` */
static int head(Rd *r, int fields, int64_t version, const char *kind, int64_t robot)
{
    const unsigned char *b;
    int64_t v, rb;
    if (take(r, 1, &b) < 0 || b[0] != (0x80 | fields) || key(r, "v") || integer(r, &v)
        || v != version || key(r, "kind") || key(r, kind) || key(r, "robot")
        || integer(r, &rb) || rb != robot)
        return -1;
    return 0;
}

/* the largest |integer| a float64 row holds exactly: a seq beyond it is left to the general
 * reading (which keeps it an int), never rounded into a row */
#define EXACT_INT ((int64_t)1 << 53)

/* one delivery into row (the link column set by the caller) */
static int delivery(Rd *r, double *row, int64_t *sender)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0 || b[0] < 0x87 || b[0] > 0x89)
        return -1;
    int fields = b[0] & 0x0f, hist;
    int64_t seq;
    double q[5], tw;
    if (key(r, "robot") || integer(r, sender) || key(r, "seq") || integer(r, &seq)
        || key(r, "t") || float64(r, row + 2) || key(r, "td") || float64(r, row + 1)
        || key(r, "z") || vec5(r, row + 4) || key(r, "zdot") || vec5(r, row + 9)
        || key(r, "hist") || boolean(r, &hist))
        return -1;
    /* the optional ones, in the packer's order: q, then tw */
    const unsigned char *mark = r->p;
    int rest = fields - 7;
    if (rest > 0 && key(r, "q") == 0) {
        if (vec5(r, q))
            return -1;
        --rest;
    } else {
        r->p = mark;
    }
    if (rest == 1) {
        if (key(r, "tw") || float64(r, &tw))
            return -1;
        --rest;
    }
    if (rest != 0 || seq > EXACT_INT || seq < -EXACT_INT)
        return -1;
    row[3] = (double)seq;
    return 0;
}

PyDoc_STRVAR(rows_doc,
"rows(payload, robot, version, senders) -> (t, tick, rows, unknown) or None\n\n"
"A canonical bundle for ``robot`` of wire ``version``: its grant time ``t``, its ``tick``,\n"
"its deliveries as bytes of float64 rows (link index in ``senders``, -1 if none, td, t,\n"
"seq, z (5), zdot (5)) and how many came from a sender not in ``senders``. None: not in\n"
"the canonical layout, or not a valid bundle for ``robot`` (decode it the general way).");

static PyObject *py_rows(PyObject *self, PyObject *args)
{
    Py_buffer pb;
    long long robot, version;
    PyObject *senders;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*LLO", &pb, &robot, &version, &senders))
        return NULL;
    PyObject *fast = PySequence_Fast(senders, "senders must be a sequence");
    if (!fast) {
        PyBuffer_Release(&pb);
        return NULL;
    }
    Py_ssize_t ns = PySequence_Fast_GET_SIZE(fast);
    int64_t *ids = PyMem_Malloc((size_t)(ns ? ns : 1) * sizeof *ids);
    PyObject *result = NULL, *blob = NULL;
    if (!ids) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t i = 0; i < ns; ++i) {
        ids[i] = PyLong_AsLongLong(PySequence_Fast_GET_ITEM(fast, i));
        if (PyErr_Occurred())
            goto done;
    }
    Rd r = {(const unsigned char *)pb.buf, (const unsigned char *)pb.buf + pb.len};
    double t;
    int tick;
    Py_ssize_t n;
    if (head(&r, 6, version, "bundle", robot) || key(&r, "t") || float64(&r, &t)
        || key(&r, "tick") || boolean(&r, &tick) || key(&r, "d") || array_len(&r, &n)
        || n > (r.end - r.p) / 8) /* a delivery takes more than 8 bytes: no huge alloc */
        goto canonical_no;
    blob = PyBytes_FromStringAndSize(NULL, n * ROW * (Py_ssize_t)sizeof(double));
    if (!blob)
        goto done;
    double *rows = (double *)PyBytes_AS_STRING(blob);
    Py_ssize_t unknown = 0;
    for (Py_ssize_t i = 0; i < n; ++i) {
        double *row = rows + i * ROW;
        int64_t sender;
        if (delivery(&r, row, &sender))
            goto canonical_no;
        row[0] = -1.0;
        for (Py_ssize_t l = 0; l < ns; ++l)
            if (ids[l] == sender) {
                row[0] = (double)l;
                break;
            }
        unknown += row[0] < 0.0;
    }
    if (r.p != r.end)
        goto canonical_no;
    result = Py_BuildValue("(dOOn)", t, tick ? Py_True : Py_False, blob, unknown);
    goto done;
canonical_no:
    result = Py_None;
    Py_INCREF(result);
done:
    Py_XDECREF(blob);
    PyMem_Free(ids);
    Py_DECREF(fast);
    PyBuffer_Release(&pb);
    return result;
}

/* ---------------------------------------------------------------- packing samples */
typedef struct {
    char *p;
} Wr;

static void put_raw(Wr *w, const void *b, size_t n)
{
    memcpy(w->p, b, n);
    w->p += n;
}

static void put_key(Wr *w, const char *s)
{
    size_t n = strlen(s);
    *w->p++ = (char)(0xa0 | n);
    put_raw(w, s, n);
}

/* a non-negative integer, shortest form (as msgspec writes it) */
static void put_uint(Wr *w, uint64_t v)
{
    int n;
    if (v < 0x80) {
        *w->p++ = (char)v;
        return;
    }
    if (v <= 0xff) {
        *w->p++ = (char)0xcc;
        n = 1;
    } else if (v <= 0xffff) {
        *w->p++ = (char)0xcd;
        n = 2;
    } else if (v <= 0xffffffffu) {
        *w->p++ = (char)0xce;
        n = 4;
    } else {
        *w->p++ = (char)0xcf;
        n = 8;
    }
    for (int i = n - 1; i >= 0; --i)
        *w->p++ = (char)((v >> (8 * i)) & 0xff);
}

static void put_f64(Wr *w, double d)
{
    uint64_t u;
    memcpy(&u, &d, sizeof u);
    *w->p++ = (char)0xcb;
    for (int i = 7; i >= 0; --i)
        *w->p++ = (char)((u >> (8 * i)) & 0xff);
}

static void put_vec(Wr *w, const double *v, int n)
{
    *w->p++ = (char)(0x90 | n);
    for (int i = 0; i < n; ++i)
        put_f64(w, v[i]);
}

/* the most one sample map takes: 15 keys (< 12 bytes each), 3 integers (9), 26 floats (9),
   the stale list (an array32 header and an integer per sender) */
#define SAMPLE_MAX(nl) (15 * 12 + 3 * 9 + 26 * 9 + 5 + 9 * (nl))

PyDoc_STRVAR(samples_doc,
"samples(robot, k0, h, last_k, wire, chart, stale, senders, tw) -> bytes\n\n"
"The sample maps of periods k0, k0 + 1, ... of robot ``robot`` (t = k h), one per row of\n"
"``wire`` (25 float64: z, q, zdot, u, nu, margins, margins_min), each with its\n"
"``chart`` (0 or 1), its stale senders (``stale``: a 0/1 per sender of ``senders`` per\n"
"row), not saturated, ``last`` for k = last_k, and ``tw``: msgspec's bytes of\n"
"nhfleet.agents.reporting.Reporting._map_of's maps, concatenated.");

static PyObject *py_samples(PyObject *self, PyObject *args)
{
    long long robot, k0, last_k;
    double h, tw;
    Py_buffer wb, cb, sb;
    PyObject *senders;
    (void)self;
    if (!PyArg_ParseTuple(args, "LLdLy*y*y*Od", &robot, &k0, &h, &last_k, &wb, &cb, &sb,
                          &senders, &tw))
        return NULL;
    PyObject *fast = PySequence_Fast(senders, "senders must be a sequence"), *out = NULL;
    uint64_t *ids = NULL;
    if (!fast)
        goto done;
    Py_ssize_t nl = PySequence_Fast_GET_SIZE(fast);
    Py_ssize_t n = wb.len / (25 * (Py_ssize_t)sizeof(double));
    if (robot < 1 || k0 < 0 || wb.len != n * 25 * (Py_ssize_t)sizeof(double)
        || cb.len != n * (Py_ssize_t)sizeof(double)
        || sb.len != n * nl * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "samples: wire must be rows of 25 float64, chart "
                        "one and stale one per sender per row, robot >= 1, k0 >= 0");
        goto done;
    }
    ids = PyMem_Malloc((size_t)(nl ? nl : 1) * sizeof *ids);
    if (!ids) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t l = 0; l < nl; ++l) {
        long long v = PyLong_AsLongLong(PySequence_Fast_GET_ITEM(fast, l));
        if (PyErr_Occurred())
            goto done;
        if (v < 0) {
            PyErr_SetString(PyExc_ValueError, "samples: senders must be >= 0");
            goto done;
        }
        ids[l] = (uint64_t)v;
    }
    out = PyBytes_FromStringAndSize(NULL, n * SAMPLE_MAX(nl));
    if (!out)
        goto done;
    Wr w = {PyBytes_AS_STRING(out)};
    const double *wire = wb.buf, *chart = cb.buf, *stale = sb.buf;
    for (Py_ssize_t p = 0; p < n; ++p) {
        const double *f = wire + 25 * p, *st = stale + nl * p;
        long long k = k0 + p;
        *w.p++ = (char)0x8f;
        put_key(&w, "robot");
        put_uint(&w, (uint64_t)robot);
        put_key(&w, "seq");
        put_uint(&w, (uint64_t)k);
        put_key(&w, "t");
        put_f64(&w, (double)k * h);
        put_key(&w, "z");
        put_vec(&w, f, 5);
        put_key(&w, "q");
        put_vec(&w, f + 5, 5);
        put_key(&w, "zdot");
        put_vec(&w, f + 10, 5);
        put_key(&w, "u");
        put_vec(&w, f + 15, 3);
        put_key(&w, "nu");
        put_vec(&w, f + 18, 3);
        put_key(&w, "margins");
        put_vec(&w, f + 21, 2);
        put_key(&w, "margins_min");
        put_vec(&w, f + 23, 2);
        put_key(&w, "saturated");
        *w.p++ = (char)0xc2;
        put_key(&w, "stale");
        Py_ssize_t ns = 0;
        for (Py_ssize_t l = 0; l < nl; ++l)
            ns += st[l] != 0.0;
        if (ns < 16) {
            *w.p++ = (char)(0x90 | ns);
        } else if (ns <= 0xffff) {
            *w.p++ = (char)0xdc;
            *w.p++ = (char)(ns >> 8);
            *w.p++ = (char)(ns & 0xff);
        } else {
            *w.p++ = (char)0xdd;
            for (int i = 3; i >= 0; --i)
                *w.p++ = (char)((ns >> (8 * i)) & 0xff);
        }
        for (Py_ssize_t l = 0; l < nl; ++l)
            if (st[l] != 0.0)
                put_uint(&w, ids[l]);
        put_key(&w, "chart");
        *w.p++ = (char)(chart[p] != 0.0);
        put_key(&w, "last");
        *w.p++ = (char)(k == last_k ? 0xc3 : 0xc2);
        put_key(&w, "tw");
        put_f64(&w, tw);
    }
    if (_PyBytes_Resize(&out, w.p - PyBytes_AS_STRING(out)) < 0)
        out = NULL;
done:
    PyMem_Free(ids);
    Py_XDECREF(fast);
    PyBuffer_Release(&wb);
    PyBuffer_Release(&cb);
    PyBuffer_Release(&sb);
    return out;
}

/* ---------------------------------------------------------------- the emulator's side */
/* the columns of a state row: seq, t, z (5), q (5), zdot (5), u (3), nu (3), margins (2),
   margins_min (2), saturated, chart, last, tw (nhfleet.net.wire.STATE_COLUMNS) */
#define SROW 31
#define S_Z 2
#define S_Q 7
#define S_ZDOT 12
#define S_TW 30

/* one sample map of pack_samples' layout into row; its robot must be ``robot`` */
static int sample(Rd *r, double *row, int64_t robot, int64_t *seq)
{
    const unsigned char *b;
    int64_t rb, chart, s;
    int saturated, last;
    Py_ssize_t ns;
    if (take(r, 1, &b) < 0 || b[0] != 0x8f || key(r, "robot") || integer(r, &rb)
        || rb != robot || key(r, "seq") || integer(r, seq) || *seq < 0 || *seq > EXACT_INT
        || key(r, "t")
        || float64(r, row + 1) || key(r, "z") || vec5(r, row + S_Z) || key(r, "q")
        || vec5(r, row + S_Q) || key(r, "zdot") || vec5(r, row + S_ZDOT) || key(r, "u")
        || vecn(r, 3, row + 17) || key(r, "nu") || vecn(r, 3, row + 20)
        || key(r, "margins") || vecn(r, 2, row + 23) || key(r, "margins_min")
        || vecn(r, 2, row + 25) || key(r, "saturated") || boolean(r, &saturated)
        || key(r, "stale") || array_len(r, &ns) || ns > r->end - r->p)
        return -1;
    for (Py_ssize_t i = 0; i < ns; ++i)
        if (integer(r, &s) || s < 1)
            return -1;
    if (key(r, "chart") || integer(r, &chart) || (chart != 0 && chart != 1)
        || key(r, "last") || boolean(r, &last) || key(r, "tw") || float64(r, row + S_TW))
        return -1;
    row[0] = (double)*seq;
    row[27] = saturated;
    row[28] = (double)chart;
    row[29] = last;
    return 0;
}

PyDoc_STRVAR(state_rows_doc,
"state_rows(payload, robot, version) -> bytes or None\n\n"
"A canonical ``states`` batch of ``robot`` of wire ``version`` (the agent's own layout:\n"
"samples() and msgspec's bytes of its maps) as bytes of float64 rows, one per sample: seq,\n"
"t, z (5), q (5), zdot (5), u (3), nu (3), margins (2), margins_min (2), saturated, chart,\n"
"last, tw. None: not in that layout, or not valid (a robot that is not ``robot``, seq not\n"
"consecutive, a float not finite): decode it the general way.");

static PyObject *py_state_rows(PyObject *self, PyObject *args)
{
    Py_buffer pb;
    long long robot, version;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*LL", &pb, &robot, &version))
        return NULL;
    Rd r = {(const unsigned char *)pb.buf, (const unsigned char *)pb.buf + pb.len};
    int64_t seq, prev = -1;
    Py_ssize_t n;
    PyObject *blob = NULL;
    if (head(&r, 4, version, "states", robot) || key(&r, "s") || array_len(&r, &n) || n < 1
        || n > (r.end - r.p) / 64) /* a sample takes more than 64 bytes: no huge alloc */
        goto canonical_no;
    blob = PyBytes_FromStringAndSize(NULL, n * SROW * (Py_ssize_t)sizeof(double));
    if (!blob)
        goto done;
    double *rows = (double *)PyBytes_AS_STRING(blob);
    for (Py_ssize_t i = 0; i < n; ++i) {
        if (sample(&r, rows + i * SROW, robot, &seq) || (i && seq != prev + 1))
            goto canonical_no;
        prev = seq;
    }
    if (r.p != r.end)
        goto canonical_no;
    PyBuffer_Release(&pb);
    return blob;
canonical_no:
    Py_CLEAR(blob);
    blob = Py_None;
    Py_INCREF(blob);
done:
    PyBuffer_Release(&pb);
    return blob;
}

/* the most one delivery map takes: 9 keys (< 8 bytes each), 2 integers (9), 18 floats (9) */
#define DELIVERY_MAX (9 * 8 + 2 * 9 + 18 * 9 + 4)

PyDoc_STRVAR(deliveries_doc,
"deliveries(rows, start, sender, tau, limit) -> (bytes, count)\n\n"
"The deliveries to one receiver of the state rows ``rows`` (state_rows) of ``sender`` from\n"
"row ``start`` on, each usable from ``td = t + tau``, for as long as ``td <= limit``:\n"
"msgspec's bytes of their maps (nhfleet.net.messages.DeliveryPacker.packed: robot, seq, t,\n"
"td, z, zdot, hist = false, q, tw), concatenated, and how many.");

static PyObject *py_deliveries(PyObject *self, PyObject *args)
{
    Py_buffer rb;
    Py_ssize_t start;
    long long sender;
    double tau, limit;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*nLdd", &rb, &start, &sender, &tau, &limit))
        return NULL;
    PyObject *out = NULL;
    Py_ssize_t n = rb.len / (SROW * (Py_ssize_t)sizeof(double));
    if (rb.len != n * SROW * (Py_ssize_t)sizeof(double) || start < 0 || start > n
        || sender < 0) {
        PyErr_SetString(PyExc_ValueError, "deliveries: rows must be rows of 31 float64, "
                        "0 <= start <= rows, sender >= 0");
        goto done;
    }
    const double *rows = rb.buf;
    Py_ssize_t end = start;
    while (end < n && rows[end * SROW + 1] + tau <= limit)
        ++end;
    out = PyBytes_FromStringAndSize(NULL, (end - start) * DELIVERY_MAX);
    if (!out)
        goto done;
    Wr w = {PyBytes_AS_STRING(out)};
    for (Py_ssize_t i = start; i < end; ++i) {
        const double *f = rows + i * SROW;
        *w.p++ = (char)0x89;
        put_key(&w, "robot");
        put_uint(&w, (uint64_t)sender);
        put_key(&w, "seq");
        put_uint(&w, (uint64_t)f[0]);
        put_key(&w, "t");
        put_f64(&w, f[1]);
        put_key(&w, "td");
        put_f64(&w, f[1] + tau);
        put_key(&w, "z");
        put_vec(&w, f + S_Z, 5);
        put_key(&w, "zdot");
        put_vec(&w, f + S_ZDOT, 5);
        put_key(&w, "hist");
        *w.p++ = (char)0xc2;
        put_key(&w, "q");
        put_vec(&w, f + S_Q, 5);
        put_key(&w, "tw");
        put_f64(&w, f[S_TW]);
    }
    if (_PyBytes_Resize(&out, w.p - PyBytes_AS_STRING(out)) < 0) {
        out = NULL;
        goto done;
    }
    PyObject *pair = Py_BuildValue("(Nn)", out, end - start);
    out = pair;
done:
    PyBuffer_Release(&rb);
    return out;
}

static PyMethodDef methods[] = {
    {"rows", py_rows, METH_VARARGS, rows_doc},
    {"samples", py_samples, METH_VARARGS, samples_doc},
    {"state_rows", py_state_rows, METH_VARARGS, state_rows_doc},
    {"deliveries", py_deliveries, METH_VARARGS, deliveries_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "nhfleet.net._rounds",
    "A lockstep round's messages as blocks of float64: a canonical grant's deliveries "
    "read, a round's samples packed; the Python interface is nhfleet.net.wire.bundle_rows "
    "and pack_samples.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__rounds(void)
{
    return PyModule_Create(&module);
}
