/* The hasta_ipc hub's relay loop in C (firmware_bridge.sim.ipcbus.IpcHub, native thread mode).
 *
 * Same behaviour as IpcHub._run/_serve/_relay in Python (the reference, tested against this):
 * poll the server socket, the wake pipe and the clients; the wake pipe readable -> return; the
 * server readable -> accept one client (appended last); a client readable -> take every packet
 * waiting on it (MSG_DONTWAIT), an empty read or an error -> the client is gone (closed). A
 * packet whose echo byte (13) is 2 is a control packet: own-frames flag (byte 12) and n
 * filters (uint32 at 8) of 9 bytes each from byte 14, after the head (uint32 can_id, uint32
 * can_mask, int8 extended: -1 either), n = 0 meaning none. Any other packet goes to every
 * client, in the order they connected, that wants it: not the sender unless it wants its own
 * frames (the default without a control packet), and only if one of its filters keeps the
 * packet's id (uint32 at 8) and extended flag (bit 0 of byte 12); the sender's copy has byte 13
 * set to 1 (an echo). A send that fails (the client does not read: its socket buffer is full)
 * counts as dropped. Packets shorter than the 14-byte head, and control packets shorter than
 * their rows, are ignored (as the Python relay ignores them).
 *
 * Loaded with ctypes (a ctypes call releases the interpreter lock, so a Python thread calling
 * hasta_hub_relay_run relays while other Python threads run); the module init only makes the
 * file importable as an extension.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <poll.h>
#include <pthread.h>
#include <sched.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <unistd.h>

#define HEAD 14 /* _HEAD.size in ipcbus.py: timestamp, id, flags, echo */
#define ECHO_BYTE 13
#define CONTROL 2
#define FILTER_SIZE 9
#define MAX_FILTERS 100
#define PACKET_MAX (16 + MAX_FILTERS * FILTER_SIZE) /* _PACKET_MAX in ipcbus.py */

typedef struct {
    uint32_t can_id, can_mask;
    int8_t ext; /* -1: either */
} Filter;

typedef struct {
    int fd;
    int own;      /* wants its own frames back */
    int nfilters; /* 0: no filters (everything) */
    Filter filters[MAX_FILTERS];
} Client;

/* What the relay counts, read by Python while it runs (plain longs: a torn read is harmless). */
typedef struct {
    long packets;  /* packets taken from the clients (control packets included) */
    long dropped;  /* sends that failed */
    long accepted; /* clients accepted */
    long clients;  /* clients connected now */
} HubStats;

static uint32_t u32(const unsigned char *p) {
    return (uint32_t)p[0] | (uint32_t)p[1] << 8 | (uint32_t)p[2] << 16 | (uint32_t)p[3] << 24;
}

static int wants(const Client *c, uint32_t aid, int ext) {
    if (c->nfilters == 0) return 1;
    for (int i = 0; i < c->nfilters; ++i) {
        const Filter *f = &c->filters[i];
        if (f->ext >= 0 && (f->ext != 0) != (ext != 0)) continue;
        if (((f->can_id ^ aid) & f->can_mask) == 0) return 1;
    }
    return 0;
}

static void control(Client *c, const unsigned char *p, ssize_t len) {
    uint32_t n = u32(p + 8);
    if (n > MAX_FILTERS || len < HEAD + (ssize_t)n * FILTER_SIZE) return; /* malformed */
    c->own = p[12] != 0;
    c->nfilters = (int)n;
    for (uint32_t i = 0; i < n; ++i) {
        const unsigned char *r = p + HEAD + i * FILTER_SIZE;
        c->filters[i].can_id = u32(r);
        c->filters[i].can_mask = u32(r + 4);
        c->filters[i].ext = (int8_t)r[8];
    }
}

static void relay(Client **clients, long n, long from, unsigned char *p, ssize_t len,
                  HubStats *st) {
    if (len < ECHO_BYTE + 1) return;
    if (p[ECHO_BYTE] == CONTROL) {
        control(clients[from], p, len);
        return;
    }
    uint32_t aid = u32(p + 8);
    int ext = p[12] & 1;
    unsigned char echo0 = p[ECHO_BYTE];
    for (long i = 0; i < n; ++i) {
        Client *c = clients[i];
        if ((i == from && !c->own) || !wants(c, aid, ext)) continue;
        p[ECHO_BYTE] = i == from ? 1 : echo0;
        if (send(c->fd, p, (size_t)len, MSG_DONTWAIT | MSG_NOSIGNAL) < 0) st->dropped += 1;
    }
    p[ECHO_BYTE] = echo0;
}

/* Relay until wake_fd is readable. rt_priority > 0: this thread runs at SCHED_FIFO with that
 * priority where permitted (else as it was). Returns 0, or -errno when poll or accept failed
 * for a reason other than an interruption. The clients' sockets are closed on return. */
int hasta_hub_relay_run(int server_fd, int wake_fd, int rt_priority, HubStats *st) {
    if (rt_priority > 0) {
        struct sched_param sp = {.sched_priority = rt_priority};
        (void)pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp);
    }
    Client **clients = NULL;
    struct pollfd *pfd = NULL;
    long n = 0, cap = 0;
    int rc = 0;
    unsigned char buf[PACKET_MAX];
    for (;;) {
        if (cap < n + 2 || pfd == NULL) {
            long ncap = cap ? 2 * cap : 16;
            while (ncap < n + 2) ncap *= 2;
            Client **nc = realloc(clients, (size_t)ncap * sizeof *nc);
            if (nc == NULL) { rc = -ENOMEM; break; }
            clients = nc;
            struct pollfd *np = realloc(pfd, (size_t)(ncap + 2) * sizeof *np);
            if (np == NULL) { rc = -ENOMEM; break; }
            pfd = np;
            cap = ncap;
        }
        pfd[0] = (struct pollfd){.fd = server_fd, .events = POLLIN};
        pfd[1] = (struct pollfd){.fd = wake_fd, .events = POLLIN};
        for (long i = 0; i < n; ++i) pfd[i + 2] = (struct pollfd){.fd = clients[i]->fd, .events = POLLIN};
        long polled = n;
        int r = poll(pfd, (nfds_t)(polled + 2), -1);
        if (r < 0) {
            if (errno == EINTR) continue;
            rc = -errno;
            break;
        }
        if (pfd[1].revents) break; /* woken: stop */
        /* the clients ready now, by their sockets (the list changes as we go) */
        int ready_fd[polled > 0 ? polled : 1];
        long nready = 0;
        for (long i = 0; i < polled; ++i)
            if (pfd[i + 2].revents) ready_fd[nready++] = clients[i]->fd;
        if (pfd[0].revents) {
            int fd = accept4(server_fd, NULL, NULL, SOCK_CLOEXEC);
            if (fd < 0) {
                if (errno != EINTR && errno != EAGAIN && errno != ECONNABORTED) {
                    rc = -errno;
                    break;
                }
            } else {
                Client *c = malloc(sizeof *c);
                if (c == NULL) { close(fd); rc = -ENOMEM; break; }
                c->fd = fd;
                c->own = 1;
                c->nfilters = 0;
                clients[n++] = c;
                st->accepted += 1;
                st->clients = n;
            }
        }
        for (long k = 0; k < nready; ++k) {
            long at = -1;
            for (long i = 0; i < n; ++i)
                if (clients[i]->fd == ready_fd[k]) { at = i; break; }
            if (at < 0) continue;
            for (;;) { /* every packet waiting on it */
                ssize_t len = recv(clients[at]->fd, buf, sizeof buf, MSG_DONTWAIT);
                if (len < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) break;
                if (len < 0 && errno == EINTR) continue;
                if (len <= 0) { /* gone (or an error: treated alike) */
                    close(clients[at]->fd);
                    free(clients[at]);
                    memmove(clients + at, clients + at + 1, (size_t)(n - at - 1) * sizeof *clients);
                    n -= 1;
                    st->clients = n;
                    break;
                }
                st->packets += 1;
                relay(clients, n, at, buf, len, st);
            }
        }
    }
    for (long i = 0; i < n; ++i) {
        close(clients[i]->fd);
        free(clients[i]);
    }
    st->clients = 0;
    free(clients);
    free(pfd);
    return rc;
}

static struct PyModuleDef hubrelay_module = {PyModuleDef_HEAD_INIT, "_hubrelay",
                                             "The hasta_ipc hub's relay loop (loaded with ctypes).",
                                             -1, NULL};

PyMODINIT_FUNC PyInit__hubrelay(void) { return PyModule_Create(&hubrelay_module); }
