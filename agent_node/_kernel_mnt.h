/* The environment's step and observation (env_server/mnt_core.py, MNTBatch) in C, included by _kernel.c.
 *
 * The same table lookups as MNTBatch._advance, observe and feasible_mask, field by field instead of numpy pass
 * by pass (every rule acts within one field); mnt_core.py keeps the numpy version as the reference and
 * tests/test_mnt_core.py compares the two bit for bit. Agent arrays are agent-major (n, R) as there. */

PyDoc_STRVAR(mnt_step_doc,
"mnt_step(act, s, status, t, any_active, stopped, kind, pay, next, unstuck, cells, collision_pays, timeout_at,\n"
"         outcomes, status_out, reward)\n\n"
"MNTBatch._advance and _publish in place: act (R, n) int64; s, status, stopped (n, R); t, any_active (R,);\n"
"kind, pay (R * cells); next, unstuck: the state tables; timeout_at: max_steps when the step count has reached\n"
"it, else 0; outcomes: the (ACTIVE, COLLISION, TIMEOUT) codes. Writes status_out (R, n) and reward (R, n).");

static PyObject *py_mnt_step(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 16) {
        PyErr_SetString(PyExc_TypeError, "mnt_step() takes 16 arguments");
        return NULL;
    }
    Buf o[12] = {0};
    Buf *act = &o[0], *s = &o[1], *status = &o[2], *t = &o[3], *any = &o[4], *stopped = &o[5], *kind = &o[6],
        *pay = &o[7], *next = &o[8], *unstuck = &o[9], *status_out = &o[10], *reward = &o[11];
    PyObject *result = NULL;
    int active_code, collision_code, timeout_code;
    const Py_ssize_t cells = PyLong_AsSsize_t(args[10]);
    const int pays = PyObject_IsTrue(args[11]);
    const long long timeout_at = PyLong_AsLongLong(args[12]);
    if ((cells == -1 || timeout_at == -1) && PyErr_Occurred()) goto done;
    if (pays < 0 || !PyArg_ParseTuple(args[13], "iii", &active_code, &collision_code, &timeout_code)) goto done;
    if (get(args[0], act, 8, 'i', 0, "act") < 0 || get(args[1], s, 8, 'i', 1, "s") < 0 ||
        get(args[2], status, 1, 'b', 1, "status") < 0 || get(args[3], t, 8, 'i', 1, "t") < 0 ||
        get(args[4], any, 1, 'b', 1, "any_active") < 0 || get(args[5], stopped, 8, 'i', 1, "stopped") < 0 ||
        get(args[6], kind, 1, 'b', 0, "kind") < 0 || get(args[7], pay, 4, 'f', 0, "pay") < 0 ||
        get(args[8], next, 8, 'i', 0, "next") < 0 || get(args[9], unstuck, 8, 'i', 0, "unstuck") < 0 ||
        get(args[14], status_out, 1, 'b', 1, "status_out") < 0 || get(args[15], reward, 4, 'f', 1, "reward") < 0)
        goto done;
    const Py_ssize_t r = count(t), n = r ? count(act) / r : 0, states = count(unstuck);
    if (r < 1 || n < 1 || n > 256 || count(act) != r * n || count(s) != n * r || count(status) != n * r ||
        count(any) != r || count(stopped) != n * r || cells < 1 || count(kind) != r * cells ||
        count(pay) != r * cells || count(next) != states * KTH_A || count(status_out) != r * n ||
        count(reward) != r * n) {
        PyErr_SetString(PyExc_ValueError, "mnt_step: arrays of inconsistent shapes");
        goto done;
    }
    const int64_t *a = (const int64_t *)act->view.buf, *nx = (const int64_t *)next->view.buf,
                  *un = (const int64_t *)unstuck->view.buf;
    int64_t *sp = (int64_t *)s->view.buf, *tp = (int64_t *)t->view.buf, *stop = (int64_t *)stopped->view.buf;
    int8_t *st = (int8_t *)status->view.buf, *so = (int8_t *)status_out->view.buf;
    const int8_t *kd = (const int8_t *)kind->view.buf;
    unsigned char *an = (unsigned char *)any->view.buf;
    const float *py = (const float *)pay->view.buf;
    float *rw = (float *)reward->view.buf;
    for (Py_ssize_t f = 0; f < r; f++)
        for (Py_ssize_t i = 0; i < n; i++) {
            const int64_t ai = a[f * n + i], si = sp[i * r + f];
            if (si < 0 || si >= states) {
                PyErr_SetString(PyExc_IndexError, "s: a state outside the tables");
                goto done;
            }
            if (st[i * r + f] == active_code && (ai < 0 || ai >= KTH_A)) {
                PyErr_Format(PyExc_ValueError, "action %lld is outside 0..%d", (long long)ai, KTH_A - 1);
                goto done;
            }
        }
    for (Py_ssize_t f = 0; f < r; f++) {
        int64_t moved[256], where[256];
        int8_t kinds[256];
        unsigned char on[256], turn[256];
        float pays_f[256];
        const Py_ssize_t base = f * cells;
        for (Py_ssize_t i = 0; i < n; i++) {
            const int64_t si = sp[i * r + f];
            on[i] = st[i * r + f] == active_code;
            moved[i] = on[i] ? nx[si * KTH_A + a[f * n + i]] : si;
            const int64_t cell = moved[i] >> 3, at = cell + base;
            kinds[i] = kd[at];
            pays_f[i] = py[at];
            where[i] = kinds[i] == active_code && on[i] ? cell : stop[i * r + f];
        }
        tp[f] += an[f];
        unsigned char any_turn = 0;
        for (Py_ssize_t i = 0; i < n; i++) {
            unsigned char collide = 0;
            for (Py_ssize_t j = 0; j < n; j++) collide |= j != i && where[j] == where[i];
            if (on[i]) st[i * r + f] = (int8_t)(collide ? collision_code : kinds[i]);
            if (collide) stop[i * r + f] = where[i];
            const unsigned char paid = pays ? on[i] : on[i] > collide;
            rw[f * n + i] = pays_f[i] * (paid ? 1.0f : 0.0f);
            turn[i] = st[i * r + f] == active_code;
            any_turn |= turn[i];
        }
        if (timeout_at > 0 && tp[f] >= timeout_at) {
            any_turn = 0;
            for (Py_ssize_t i = 0; i < n; i++) {
                if (turn[i]) st[i * r + f] = (int8_t)timeout_code;
                any_turn |= st[i * r + f] == active_code;
            }
        }
        an[f] = any_turn;
        for (Py_ssize_t i = 0; i < n; i++) {
            sp[i * r + f] = turn[i] ? un[moved[i]] : moved[i];
            so[f * n + i] = st[i * r + f];
        }
    }
    result = Py_NewRef(Py_None);
done:
    release(o, 12);
    return result;
}

#define KTH_LANES 32 /* bytes per row of the lane table (mnt_core._Tables.rows) */

PyDoc_STRVAR(mnt_observe_doc,
"mnt_observe(s, status, codes, base, rows, agent_code, agent_sentinel, n_mines, standing, numerator, offset,\n"
"            out, feasible, feasible_out, mask_out)\n\n"
"MNTBatch.observe into out (R, n, obs_dim): with agent sonar (agent_code not None) the agents' object codes\n"
"codes[n_mines + 1 + j] are set first (standing, by status: agent_code[s], else agent_sentinel); then lane l\n"
"of agent i is numerator[l] / min_o rows[codes[o] + base[s[i]], l] + offset[l]. With a table feasible\n"
"(states, 5) (else None), MNTBatch.feasible_mask too, feasible_out (R, n, 5) = feasible[s], and the action\n"
"mask mask_out (R, n, 5): feasible_out where the agent is active (status 0), else False.");

static PyObject *py_mnt_observe(PyObject *self, PyObject *const *args, Py_ssize_t nargs) {
    (void)self;
    if (nargs != 15) {
        PyErr_SetString(PyExc_TypeError, "mnt_observe() takes 15 arguments");
        return NULL;
    }
    Buf o[13] = {0};
    Buf *s = &o[0], *status = &o[1], *codes = &o[2], *base = &o[3], *rows = &o[4], *acode = &o[5],
        *standing = &o[6], *num = &o[7], *off = &o[8], *out = &o[9];
    PyObject *result = NULL;
    const int sonar = args[5] != Py_None;
    const long long sentinel = PyLong_AsLongLong(args[6]);
    const Py_ssize_t n_mines = PyLong_AsSsize_t(args[7]);
    if ((sentinel == -1 || n_mines == -1) && PyErr_Occurred()) goto done;
    if (get(args[0], s, 8, 'i', 0, "s") < 0 || get(args[1], status, 1, 'b', 0, "status") < 0 ||
        get(args[2], codes, 8, 'i', 1, "codes") < 0 || get(args[3], base, 8, 'i', 0, "base") < 0 ||
        get(args[4], rows, 1, 'b', 0, "rows") < 0 || (sonar && get(args[5], acode, 8, 'i', 0, "agent_code") < 0) ||
        get(args[8], standing, 1, 'b', 0, "standing") < 0 || get(args[9], num, 4, 'f', 0, "numerator") < 0 ||
        get(args[10], off, 4, 'f', 0, "offset") < 0 || get(args[11], out, 4, 'f', 1, "out") < 0)
        goto done;
    const int masks = args[12] != Py_None;
    if (masks && (get(args[12], &o[10], 1, 'b', 0, "feasible") < 0 ||
                  get(args[13], &o[11], 1, 'b', 1, "feasible_out") < 0 ||
                  get(args[14], &o[12], 1, 'b', 1, "mask_out") < 0))
        goto done;
    const Py_ssize_t dim = count(num), states = count(base);
    if (rows->view.ndim != 2 || out->view.ndim != 3 || out->view.shape[2] != dim || count(off) != dim) {
        PyErr_SetString(PyExc_ValueError, "mnt_observe: rows (N, W) and out (R, n, obs_dim) expected");
        goto done;
    }
    const Py_ssize_t width = rows->view.shape[1], n_rows = rows->view.shape[0];
    const Py_ssize_t r = out->view.shape[0], n = out->view.shape[1], n_obj = r ? count(codes) / r : 0;
    if (width != KTH_LANES || dim > width || count(s) != n * r || count(status) != n * r ||
        count(codes) != n_obj * r ||
        n_obj < n_mines + 2 + (sonar ? n : 0) || (sonar && count(acode) != states) ||
        (masks && (count(&o[10]) < states * 5 || count(&o[11]) != n * r * 5 || count(&o[12]) != n * r * 5))) {
        PyErr_SetString(PyExc_ValueError, "mnt_observe: arrays of inconsistent shapes");
        goto done;
    }
    const int64_t *sp = (const int64_t *)s->view.buf, *bp = (const int64_t *)base->view.buf;
    const int8_t *st = (const int8_t *)status->view.buf;
    const unsigned char *stand = (const unsigned char *)standing->view.buf, *tab = (const unsigned char *)rows->view.buf;
    int64_t *cp = (int64_t *)codes->view.buf;
    const float *nu = (const float *)num->view.buf, *of = (const float *)off->view.buf;
    float *y = (float *)out->view.buf;
    for (Py_ssize_t i = 0; i < n * r; i++)
        if (sp[i] < 0 || sp[i] >= states || st[i] < 0 || st[i] >= count(standing)) {
            PyErr_SetString(PyExc_IndexError, "s or status outside the tables");
            goto done;
        }
    if (sonar) {
        const int64_t *ac = (const int64_t *)acode->view.buf;
        for (Py_ssize_t j = 0; j < n; j++)
            for (Py_ssize_t f = 0; f < r; f++)
                cp[(n_mines + 1 + j) * r + f] = stand[st[j * r + f]] ? ac[sp[j * r + f]] : sentinel;
    }
    for (Py_ssize_t f = 0; f < r; f++)
        for (Py_ssize_t i = 0; i < n; i++) {
            unsigned char least[KTH_LANES];
            const int64_t b = bp[sp[i * r + f]];
            memset(least, 0xFF, sizeof least);
            for (Py_ssize_t o2 = 0; o2 < n_obj; o2++) {
                const int64_t at = cp[o2 * r + f] + b;
                if (at < 0 || at >= n_rows) {
                    PyErr_SetString(PyExc_IndexError, "codes: an object outside the lane table");
                    goto done;
                }
                const unsigned char *row = tab + at * KTH_LANES;
                for (int l = 0; l < KTH_LANES; l++) least[l] = row[l] < least[l] ? row[l] : least[l];
            }
            float *yi = y + (f * n + i) * dim;
            for (Py_ssize_t l = 0; l < dim; l++) yi[l] = nu[l] / (float)least[l] + of[l];
            if (masks) {
                const unsigned char *fe = (const unsigned char *)o[10].view.buf + sp[i * r + f] * 5;
                unsigned char *fo = (unsigned char *)o[11].view.buf + (f * n + i) * 5,
                              *mo = (unsigned char *)o[12].view.buf + (f * n + i) * 5;
                for (int a = 0; a < 5; a++) {
                    fo[a] = fe[a];
                    mo[a] = st[i * r + f] == 0 && fe[a];
                }
            }
        }
    result = Py_NewRef(Py_None);
done:
    release(o, 13);
    return result;
}
