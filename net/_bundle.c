/*
 * net/_bundle.c -- a lockstep bundle's deliveries as one block of floats (CPython extension
 * nhfleet.net._bundle; the Python interface and reference: nhfleet.net.bundle_rows).
 *
 * A lockstep agent's grant brings ~100 deliveries a round. Decoded into objects (a
 * structure, two tuples and their floats each), they cost more of the agent's CPU than
 * the physics, on the cold caches of a fleet's processes taking turns. This reads the
 * payload in one pass into rows of doubles that the compiled round takes as they are.
 *
 * It reads only the canonical layout, the one the emulator packs (Bundle.spliced of
 * DeliveryPacker items): a map of v, kind, robot, t, tick, d in that order, each delivery a
 * map of robot, seq, t, td, z, zdot, hist and optionally q, tw in that order, every float a
 * float64, every vector of 5 of them. Anything else (another order, a float32, a missing
 * or extra field, trailing bytes) is "not canonical": the caller decodes it the general
 * way (msgspec, with its checks and its messages). Within the layout it checks what that
 * way checks: the version, the kind, the robot, every float finite. So a payload is either
 * taken here with the values the general way would give, or left to it.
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

static int vec5(Rd *r, double *v)
{
    const unsigned char *b;
    if (take(r, 1, &b) < 0 || b[0] != 0x95)
        return -1;
    for (int i = 0; i < 5; ++i)
        if (float64(r, v + i) < 0)
            return -1;
    return 0;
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
    if (rest != 0)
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
    const unsigned char *b;
    int64_t v, rb;
    double t;
    int tick;
    Py_ssize_t n;
    if (take(&r, 1, &b) < 0 || b[0] != 0x86 || key(&r, "v") || integer(&r, &v) || v != version
        || key(&r, "kind") || key(&r, "bundle") || key(&r, "robot") || integer(&r, &rb)
        || rb != robot || key(&r, "t") || float64(&r, &t) || key(&r, "tick")
        || boolean(&r, &tick) || key(&r, "d") || array_len(&r, &n)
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

static PyMethodDef methods[] = {
    {"rows", py_rows, METH_VARARGS, rows_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "nhfleet.net._bundle",
    "A canonical lockstep bundle's deliveries as one block of float64 rows; the Python "
    "interface is nhfleet.net.bundle_rows.",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__bundle(void)
{
    return PyModule_Create(&module);
}
