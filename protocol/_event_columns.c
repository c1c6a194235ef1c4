/* Event payloads → columns, the estimator's hot path (wrapped by protocol/event_columns.py).
 *
 * A burst of msgpack event payloads of one robot becomes four int64 columns (seq, state index,
 * event index, policy version) in one pass, with no Python object made per event. It accepts only
 * the plain case, every event a map holding exactly the schema's eight fields, each once:
 *   v the schema version (an int) · robot the expected one · seq ≥ 1 · t a finite number ·
 *   state, event, next names of the plant with δ(state, event) = next · policy ≥ 0.
 * Anything else, malformed or merely unusual (an extra field, a repeated key, v sent as 1.0, an
 * int beyond int64), makes `columns` return None, and the caller takes the reference path
 * (protocol.messages), which accepts or rejects each payload and names the reason. So this parser
 * must never accept what the reference rejects; it may refuse what the reference accepts.
 *
 * table(states, events, delta, version) → capsule: the plant's names in two hash tables, δ, and the
 *     schema version events must carry.
 * columns(table, payloads, robot, max_payload_bytes, max_events_per_message)
 *     → (seq, state, event, policy), each column int64 as bytes, or None.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

/* -- names: open addressing over FNV-1a ------------------------------------------------------- */

typedef struct {
    const char *name; /* into Names.blob; NULL: empty slot */
    Py_ssize_t size;
    int64_t index;
} Slot;

typedef struct {
    Slot *slots;
    size_t mask; /* slots − 1, a power of two minus one */
    char *blob;
} Names;

static uint64_t fnv1a(const char *bytes, Py_ssize_t size) {
    uint64_t hash = 1469598103934665603ULL;
    for (Py_ssize_t k = 0; k < size; k++) {
        hash = (hash ^ (unsigned char)bytes[k]) * 1099511628211ULL;
    }
    return hash;
}

/* Equal bytes; names are short, where a loop beats a call to memcmp. */
static inline int same(const char *a, const char *b, Py_ssize_t size) {
    for (Py_ssize_t k = 0; k < size; k++) {
        if (a[k] != b[k]) return 0;
    }
    return 1;
}

static int64_t names_find(const Names *names, const char *name, Py_ssize_t size) {
    for (size_t at = fnv1a(name, size) & names->mask;; at = (at + 1) & names->mask) {
        const Slot *slot = &names->slots[at];
        if (slot->name == NULL) return -1;
        if (slot->size == size && same(slot->name, name, size)) return slot->index;
    }
}

static void names_free(Names *names) {
    PyMem_Free(names->slots);
    PyMem_Free(names->blob);
}

/* The names of a list of str, each at its position; -1 with an exception set on failure. */
static int names_build(Names *names, PyObject *list) {
    Py_ssize_t count = PyList_Size(list), total = 0;
    if (count < 0) return -1;
    size_t slots = 2;
    while (slots < 2 * (size_t)count) slots *= 2; /* at most half full: short probes */
    names->mask = slots - 1;
    names->slots = PyMem_Calloc(slots, sizeof(Slot));
    for (Py_ssize_t k = 0; k < count; k++) {
        Py_ssize_t size;
        if (PyUnicode_AsUTF8AndSize(PyList_GET_ITEM(list, k), &size) == NULL) return -1;
        total += size;
    }
    names->blob = PyMem_Malloc((size_t)total + 1);
    if (names->slots == NULL || names->blob == NULL) {
        PyErr_NoMemory();
        return -1;
    }
    char *cursor = names->blob;
    for (Py_ssize_t k = 0; k < count; k++) {
        Py_ssize_t size;
        const char *name = PyUnicode_AsUTF8AndSize(PyList_GET_ITEM(list, k), &size);
        memcpy(cursor, name, (size_t)size);
        if (names_find(names, cursor, size) >= 0) {
            PyErr_Format(PyExc_ValueError, "name %R appears twice", PyList_GET_ITEM(list, k));
            return -1;
        }
        size_t at = fnv1a(cursor, size) & names->mask;
        while (names->slots[at].name != NULL) at = (at + 1) & names->mask;
        names->slots[at] = (Slot){cursor, size, k};
        cursor += size;
    }
    return 0;
}

typedef struct {
    Names states, events;
    int64_t *delta; /* n×m, row-major, −1 where undefined */
    int64_t n_states, n_events;
    int64_t version; /* the schema version an event's "v" must equal */
} Table;

static void table_free(PyObject *capsule) {
    Table *table = PyCapsule_GetPointer(capsule, "lmid.event_table");
    if (table == NULL) return;
    names_free(&table->states);
    names_free(&table->events);
    PyMem_Free(table->delta);
    PyMem_Free(table);
}

static PyObject *table_new(PyObject *Py_UNUSED(module), PyObject *args) {
    PyObject *states, *events;
    Py_buffer delta;
    long long version;
    if (!PyArg_ParseTuple(args, "O!O!y*L", &PyList_Type, &states, &PyList_Type, &events, &delta, &version)) {
        return NULL;
    }
    Table *table = PyMem_Calloc(1, sizeof(Table));
    if (table == NULL) {
        PyBuffer_Release(&delta);
        return PyErr_NoMemory();
    }
    table->n_states = PyList_GET_SIZE(states);
    table->n_events = PyList_GET_SIZE(events);
    table->version = (int64_t)version;
    PyObject *capsule = PyCapsule_New(table, "lmid.event_table", table_free);
    if (capsule == NULL) {
        PyMem_Free(table);
        PyBuffer_Release(&delta);
        return NULL;
    }
    if ((size_t)delta.len != (size_t)(table->n_states * table->n_events) * sizeof(int64_t)) {
        PyErr_SetString(PyExc_ValueError, "delta must hold n_states × n_events int64");
    } else if (names_build(&table->states, states) == 0 && names_build(&table->events, events) == 0) {
        table->delta = PyMem_Malloc((size_t)delta.len + 1);
        if (table->delta == NULL) {
            PyErr_NoMemory();
        } else {
            memcpy(table->delta, delta.buf, (size_t)delta.len);
        }
    }
    PyBuffer_Release(&delta);
    if (PyErr_Occurred()) {
        Py_DECREF(capsule);
        return NULL;
    }
    return capsule;
}

/* -- msgpack reading: each reader returns 0, or −1 for anything it does not accept ---------- */

typedef struct {
    const unsigned char *at, *end;
} Reader;

static int take(Reader *r, Py_ssize_t size, const unsigned char **bytes) {
    if (r->end - r->at < size) return -1;
    *bytes = r->at;
    r->at += size;
    return 0;
}

static uint64_t big_endian(const unsigned char *bytes, int size) {
    uint64_t value = 0;
    for (int k = 0; k < size; k++) value = (value << 8) | bytes[k];
    return value;
}

/* A length after a one-byte tag: the fix form's low bits, or a 1/2/4-byte big-endian field. */
static inline int length(Reader *r, unsigned fix_base, unsigned fix_mask, unsigned tag8, unsigned tag16, unsigned tag32,
                  Py_ssize_t *size) {
    const unsigned char *tag, *bytes;
    if (take(r, 1, &tag) < 0) return -1;
    int width = *tag == tag8 ? 1 : *tag == tag16 ? 2 : *tag == tag32 ? 4 : 0;
    if (width == 0) {
        if ((*tag & ~fix_mask) != fix_base) return -1;
        *size = *tag & fix_mask;
        return 0;
    }
    if (take(r, width, &bytes) < 0) return -1;
    *size = (Py_ssize_t)big_endian(bytes, width);
    return 0;
}

static int read_map(Reader *r, Py_ssize_t *size) { return length(r, 0x80, 0x0f, 0x100, 0xde, 0xdf, size); }
static int read_array(Reader *r, Py_ssize_t *size) { return length(r, 0x90, 0x0f, 0x100, 0xdc, 0xdd, size); }

static int read_str(Reader *r, const char **text, Py_ssize_t *size) {
    const unsigned char *bytes;
    if (length(r, 0xa0, 0x1f, 0xd9, 0xda, 0xdb, size) < 0 || take(r, *size, &bytes) < 0) return -1;
    *text = (const char *)bytes;
    return 0;
}

/* An integer in any msgpack int form that fits int64 (bool and float are other tags). */
static int read_int(Reader *r, int64_t *value) {
    const unsigned char *tag, *bytes;
    if (take(r, 1, &tag) < 0) return -1;
    unsigned t = *tag;
    if (t <= 0x7f || t >= 0xe0) {
        *value = (int8_t)t;
        return 0;
    }
    static const int widths[] = {1, 2, 4, 8}; /* 0xcc–0xcf unsigned, 0xd0–0xd3 signed */
    if (t < 0xcc || t > 0xd3) return -1;
    int width = widths[(t - 0xcc) % 4];
    if (take(r, width, &bytes) < 0) return -1;
    uint64_t raw = big_endian(bytes, width);
    if (t <= 0xcf) {
        if (raw > (uint64_t)INT64_MAX) return -1;
        *value = (int64_t)raw;
    } else {
        int shift = 64 - 8 * width; /* sign-extend */
        *value = (int64_t)(raw << shift) >> shift;
    }
    return 0;
}

/* A finite number: an int, or a float32/float64 that is not NaN or infinite. */
static int read_finite(Reader *r) {
    const unsigned char *bytes;
    if (r->at < r->end && (*r->at == 0xca || *r->at == 0xcb)) {
        int width = *r->at == 0xca ? 4 : 8;
        r->at++;
        if (take(r, width, &bytes) < 0) return -1;
        uint64_t raw = big_endian(bytes, width);
        double value;
        if (width == 4) {
            uint32_t narrow = (uint32_t)raw;
            float f;
            memcpy(&f, &narrow, sizeof f);
            value = f;
        } else {
            memcpy(&value, &raw, sizeof value);
        }
        return isfinite(value) ? 0 : -1;
    }
    int64_t ignored;
    return read_int(r, &ignored);
}

/* -- one event ------------------------------------------------------------------------------ */

enum { F_V, F_ROBOT, F_SEQ, F_T, F_STATE, F_EVENT, F_NEXT, F_POLICY, N_FIELDS };

/* Which field a key names, or −1 (by length first: constant-size memcmp compiles to a compare). */
static int field_of(const char *key, Py_ssize_t size) {
    switch (size) {
        case 1:
            return key[0] == 'v' ? F_V : key[0] == 't' ? F_T : -1;
        case 3:
            return memcmp(key, "seq", 3) == 0 ? F_SEQ : -1;
        case 4:
            return memcmp(key, "next", 4) == 0 ? F_NEXT : -1;
        case 5:
            return memcmp(key, "robot", 5) == 0   ? F_ROBOT
                   : memcmp(key, "state", 5) == 0 ? F_STATE
                   : memcmp(key, "event", 5) == 0 ? F_EVENT
                                                  : -1;
        case 6:
            return memcmp(key, "policy", 6) == 0 ? F_POLICY : -1;
        default:
            return -1;
    }
}

typedef struct {
    const char *robot;
    Py_ssize_t robot_size;
} Expect;

static int read_name(Reader *r, const Names *names, int64_t *index) {
    const char *text;
    Py_ssize_t size;
    if (read_str(r, &text, &size) < 0) return -1;
    *index = names_find(names, text, size);
    return *index < 0 ? -1 : 0;
}

static int read_event(Reader *r, const Table *table, const Expect *expect, int64_t *out /* seq, s, e, policy */) {
    Py_ssize_t size;
    if (read_map(r, &size) < 0 || size != N_FIELDS) return -1;
    unsigned seen = 0;
    int64_t value, next = -1;
    for (Py_ssize_t k = 0; k < size; k++) {
        const char *key, *text;
        Py_ssize_t key_size, text_size;
        if (read_str(r, &key, &key_size) < 0) return -1;
        int f = field_of(key, key_size);
        if (f < 0 || (seen & (1u << f))) return -1;
        seen |= 1u << f;
        int failed;
        switch (f) {
            case F_V:
                failed = read_int(r, &value) < 0 || value != table->version;
                break;
            case F_ROBOT:
                failed = read_str(r, &text, &text_size) < 0 || text_size != expect->robot_size ||
                         !same(text, expect->robot, text_size);
                break;
            case F_SEQ:
                failed = read_int(r, &out[0]) < 0 || out[0] < 1;
                break;
            case F_T:
                failed = read_finite(r) < 0;
                break;
            case F_STATE:
                failed = read_name(r, &table->states, &out[1]) < 0;
                break;
            case F_EVENT:
                failed = read_name(r, &table->events, &out[2]) < 0;
                break;
            case F_NEXT:
                failed = read_name(r, &table->states, &next) < 0;
                break;
            default: /* F_POLICY */
                failed = read_int(r, &out[3]) < 0 || out[3] < 0;
        }
        if (failed) return -1;
    }
    return table->delta[out[1] * table->n_events + out[2]] == next && next >= 0 ? 0 : -1;
}

/* -- the batch ------------------------------------------------------------------------------ */

/* How many events a payload holds (a map: one; an array: its length), or −1. */
static Py_ssize_t events_in(const char *bytes, Py_ssize_t size, Py_ssize_t max_per_message) {
    Reader r = {(const unsigned char *)bytes, (const unsigned char *)bytes + size};
    Py_ssize_t count;
    if (size > 0 && (((unsigned char)bytes[0] & 0xf0) == 0x80 || (unsigned char)bytes[0] == 0xde ||
                     (unsigned char)bytes[0] == 0xdf)) {
        return 1;
    }
    /* a valid event takes at least 47 bytes (its keys alone 38): a claimed count beyond what the
       payload can hold is refused before anything is allocated for it */
    if (read_array(&r, &count) < 0 || count > max_per_message || count > size / 32) return -1;
    return count;
}

static int fill(const char *bytes, Py_ssize_t size, const Table *table, const Expect *expect, int64_t *columns[4],
                Py_ssize_t *row) {
    Reader r = {(const unsigned char *)bytes, (const unsigned char *)bytes + size};
    Py_ssize_t count = 1;
    if (((unsigned char)bytes[0] & 0xf0) == 0x90 || (unsigned char)bytes[0] == 0xdc ||
        (unsigned char)bytes[0] == 0xdd) {
        if (read_array(&r, &count) < 0) return -1;
    }
    for (Py_ssize_t k = 0; k < count; k++, (*row)++) {
        int64_t event[4];
        if (read_event(&r, table, expect, event) < 0) return -1;
        for (int c = 0; c < 4; c++) columns[c][*row] = event[c];
    }
    return r.at == r.end ? 0 : -1; /* nothing may trail the message */
}

static PyObject *columns(PyObject *Py_UNUSED(module), PyObject *args) {
    PyObject *capsule, *payloads;
    Expect expect;
    Py_ssize_t max_payload, max_per_message;
    if (!PyArg_ParseTuple(args, "OO!s#nn", &capsule, &PyList_Type, &payloads, &expect.robot, &expect.robot_size,
                          &max_payload, &max_per_message)) {
        return NULL;
    }
    const Table *table = PyCapsule_GetPointer(capsule, "lmid.event_table");
    if (table == NULL) return NULL;
    Py_ssize_t n_payloads = PyList_GET_SIZE(payloads), total = 0;
    for (Py_ssize_t k = 0; k < n_payloads; k++) {
        PyObject *payload = PyList_GET_ITEM(payloads, k);
        if (!PyBytes_Check(payload)) {
            PyErr_SetString(PyExc_TypeError, "payloads must be bytes");
            return NULL;
        }
        Py_ssize_t size = PyBytes_GET_SIZE(payload);
        Py_ssize_t count = size > max_payload ? -1 : events_in(PyBytes_AS_STRING(payload), size, max_per_message);
        if (count < 0) Py_RETURN_NONE;
        total += count;
    }
    /* one buffer, the four columns one after the other: one bytes object, one numpy view over it */
    PyObject *buffer = PyBytes_FromStringAndSize(NULL, 4 * total * (Py_ssize_t)sizeof(int64_t));
    if (buffer == NULL) return NULL;
    int64_t *cols[4];
    for (int c = 0; c < 4; c++) cols[c] = (int64_t *)PyBytes_AS_STRING(buffer) + c * total;
    Py_ssize_t row = 0;
    for (Py_ssize_t k = 0; k < n_payloads; k++) {
        PyObject *payload = PyList_GET_ITEM(payloads, k);
        if (fill(PyBytes_AS_STRING(payload), PyBytes_GET_SIZE(payload), table, &expect, cols, &row) < 0) {
            Py_DECREF(buffer);
            Py_RETURN_NONE;
        }
    }
    return buffer;
}

static PyMethodDef METHODS[] = {
    {"table", table_new, METH_VARARGS, "table(states, events, delta, version) -> the plant's lookup table"},
    {"columns", columns, METH_VARARGS,
     "columns(table, payloads, robot, max_payload_bytes, max_events_per_message) -> the seq, state, event and "
     "policy columns one after the other as int64 bytes, or None if any payload is not a plain valid event "
     "message of that robot"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_event_columns", NULL, -1, METHODS, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__event_columns(void) { return PyModule_Create(&MODULE); }
