/* The simulated arm's hardware in compiled code: the CAN wires, the motors' MIT firmware and the plant FMU.
 *
 * One thread (sh_start) serves everything; Python only sets it up (sh_new, sh_add_wire, sh_add_motor,
 * sh_set_plant), changes faults (sh_set_faults), and reads counters (sh_counters) and the truth
 * (sh_read_truth). beltarmd/sim/host.py is the binding.
 *
 * Wires ("unixcan"): AF_UNIX SOCK_SEQPACKET, <dir>/<channel>.sock, the datagrams of
 * beltarmd/io/can/unixcan.py (32 bytes: kind, flags, dlc, pad, id, two float64 stamps, 8 data bytes).
 * A frame occupies the wire for its stuffed length in bits / bitrate; when the wire goes idle, of the frames
 * whose arrival has passed, the lowest id goes next (ties: the earlier one); a frame is decided once the
 * instant of its start has passed. Other nodes get it at its end plus their adapter latency (nodes "on the
 * wire", local ones, at its start, stamped with its end); error frames reach every other node at once.
 * Wires ("socketcan"): a raw CAN socket on an interface (vcan0 in the HIL guest); the kernel is the wire,
 * a frame's end is when it is read.
 *
 * Plant time runs on the wire's clock (CLOCK_MONOTONIC). At each command frame's end the plant FMU is
 * integrated from the plant time to the firmware's control cycle in which the frame ended (cycle_s, 25 us at
 * its 40 kHz) with the motors' present laws, the addressed motor samples its encoder for its reply, then
 * applies its new command. While no frame comes the plant follows
 * the clock IDLE horizon behind it. Every integration is split at the points of a fixed grid (grid_s) and
 * at the motors' CAN-timeout instants, so the plant's path depends only on the frames' end times.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>
#include <net/if.h>
#include <sys/ioctl.h>
#include <linux/can.h>
#include <linux/can/raw.h>

#define MAX_WIRES 8
#define MAX_NODES 32
#define MAX_MOTORS 16
#define MAX_PENDING 512
#define MAX_DELIVERIES 4096
#define N_JOINTS 4
#define N_LAW (5 * N_JOINTS)
#define N_OUT (6 * N_JOINTS + 1)
#define TRUTH_VALUES 27
#define TRUTH_CAPACITY 32768
#define DGRAM 32
#define ERROR_FRAME_BITS 20
#define FLAG_EXTENDED 1
#define FLAG_REMOTE 2
#define FLAG_ERROR 4
#define TWO_PI 6.283185307179586
#define WAKE_SLACK_S 50e-6        /* the thread wakes this late: events of both buses in one pass */

/* ------------------------------------------------------------------------------------------ set-up records */
typedef struct {                  /* one motor's firmware, as beltarmd.sim.firmware describes it */
    int wire;                     /* index of its wire */
    int can_id;
    double p_range[2], v_range[2], kp_range[2], kd_range[2], t_range[2];
    int reply_bytes;              /* 6, 7 or 8 */
    int peak_current;             /* the torque field is the peak since the last command (bgkatz-7, when on) */
    double timeout_s;             /* CAN timeout (0: none) */
    double gear_ratio;            /* encoder: rotor turns per output turn */
    int has_offset;               /* 0: the encoder reads the plant's angle */
    double offset;                /* single-turn zero's offset (rad, rotor) */
    int wiring;                   /* +1, or -1: turns the other way round */
    double torque_limit;          /* Nm */
} MotorConfig;

typedef struct {                  /* run-time faults (beltarmd.sim.faults.Faults) */
    double drop_fraction, delay_s, corrupt_fraction, out_of_range_fraction, unknown_id_fraction;
    uint32_t silent_motors;       /* bit per motor */
    uint32_t bus_off;             /* bit per wire */
    int blocked_joint;            /* -1: none */
    uint64_t seed;
} Faults;

enum {  C_FRAMES, C_COMMANDS, C_SPECIAL, C_REPLIES, C_DROPPED, C_DELAYED, C_CORRUPTED, C_OUT_OF_RANGE,
        C_UNKNOWN_ID, C_SILENCED, C_BUS_OFF_DISCARDED, C_IGNORED, C_LATE_COMMANDS, C_SEGMENTS, C_IDLE_STEPS,
        C_TRUTH_LOST, C_TIMEOUTS, C_BUSY_NS, C_WAKEUPS, N_COUNTERS };

typedef int (*SetRealFn)(void *, const unsigned int *, size_t, const double *);
typedef int (*GetRealFn)(void *, const unsigned int *, size_t, double *);
typedef int (*SetBooleanFn)(void *, const unsigned int *, size_t, const int *);
typedef int (*DoStepFn)(void *, double, double, int);

/* ------------------------------------------------------------------------------------------ state */
typedef struct { int fd; int hello; int local; double latency; } Node;

typedef struct {
    double arrival; uint64_t seq; int sender;   /* node index, or -1: a motor of this wire */
    uint32_t id; uint8_t flags, dlc; uint8_t data[8];
} Pending;

typedef struct { double due; uint64_t seq; int wire; int node; uint8_t dgram[DGRAM]; } Delivery;

typedef struct {
    int kind;                     /* 0 unixcan, 1 socketcan */
    char path[108];
    int listener;                 /* unixcan listener; socketcan: the raw socket */
    int bitrate;
    double latency;
    Node nodes[MAX_NODES]; int n_nodes;
    Pending pending[MAX_PENDING]; int n_pending;
    double free_at;
    uint32_t unused_id;
    double stats[8];              /* frames, error_frames, busy_s, max_wait_s, late_deliveries, max_late_s,
                                     nodes_refused, pending_lost */
} Wire;

typedef struct {
    MotorConfig c;
    int enabled;
    double cmd[5];                /* p_des, v_des, kp, kd, t_ff (the firmware's frame) */
    double cmd_time;              /* plant time of the last regular command (-inf: none) */
    int powered; double power_offset;
    double peak_torque;
} Motor;

typedef struct {
    pthread_t thread; int running; volatile int stopping;
    int wake[2];
    pthread_mutex_t lock;         /* faults in, counters and truth out */
    Wire wires[MAX_WIRES]; int n_wires;
    Motor motors[MAX_MOTORS]; int n_motors;
    uint32_t reply_can_id;
    double temperature_C, supply_voltage_V; int peak_current_torque;
    uint32_t err_busoff, err_restarted, err_ack;
    /* plant */
    void *component; SetRealFn set_real; GetRealFn get_real; SetBooleanFn set_boolean; DoStepFn do_step;
    unsigned int in_vr[N_LAW], out_vr[N_OUT], blocked_vr[N_JOINTS];
    double law[N_LAW], out[N_OUT];
    int have_plant;
    int started; double plant_start;  /* wire time of plant time 0 */
    double plant_time;                /* s since plant_start */
    double grid_s, horizon_s, cycle_s;   /* the integration grid, the idle horizon, the firmware's cycle */
    /* faults */
    Faults faults, faults_in; int faults_changed; uint32_t bus_off_seen; int blocked_seen;
    uint64_t rng; int corrupt_toggle;
    /* deliveries (min-heap on due, seq) */
    Delivery heap[MAX_DELIVERIES]; int n_heap;
    uint64_t seq;
    /* out */
    uint64_t counters[N_COUNTERS];
    uint64_t reply_wait_us[1001];     /* histogram: a reply's start after the end of the frame it answers */
    double truth[TRUTH_CAPACITY][TRUTH_VALUES]; int truth_head, truth_count;
    /* the clock: CLOCK_MONOTONIC, or (lock-step) the one sh_set_clock sets */
    int manual_clock; double clock; uint64_t clock_gen, done_gen; pthread_cond_t done;
    char error[256];
} Host;

static double mono(void) {
    struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}
static double host_now(Host *h) {
    if (!h->manual_clock) return mono();
    pthread_mutex_lock(&h->lock); double t = h->clock; pthread_mutex_unlock(&h->lock);
    return t;
}
/* a pass's busy time on CLOCK_MONOTONIC (vDSO: no system call; the CPU-time clock costs one per read, two
 * per pass: 5 % of the thread); the thread runs SCHED_FIFO off the loop's core, so its passes are rarely
 * preempted and their wall time is their CPU time */
static uint64_t busy_clock_ns(void) {
    struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + ts.tv_nsec;
}
static double uniform(Host *h) {  /* splitmix64 */
    uint64_t z = (h->rng += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull; z = (z ^ (z >> 27)) * 0x94D049BB133111EBull; z ^= z >> 31;
    return (z >> 11) * (1.0 / 9007199254740992.0);
}

/* ------------------------------------------------------------------------------------------ CAN frame length */
static unsigned crc15(const uint8_t *bytes, int n) {
    unsigned crc = 0;
    for (int k = 0; k < n; k++)
        for (int b = 7; b >= 0; b--) {
            unsigned bit = (bytes[k] >> b) & 1u, top = (crc >> 14) & 1u;
            crc = (crc << 1) & 0x7FFF;
            if (bit ^ top) crc ^= 0x4599;
        }
    return crc;
}
/* bits on the wire of a base data frame (busload.stuffed_frame_bits): 47 + 8n plus the stuff bits of SOF..CRC */
static int stuffed_bits(uint32_t id, int n, const uint8_t *data) {
    uint8_t bits[128]; int len = 0;
    bits[len++] = 0;                                            /* SOF */
    for (int b = 10; b >= 0; b--) bits[len++] = (id >> b) & 1;
    bits[len++] = 0; bits[len++] = 0; bits[len++] = 0;           /* RTR, IDE, r0 */
    for (int b = 3; b >= 0; b--) bits[len++] = (n >> b) & 1;
    for (int k = 0; k < n; k++) for (int b = 7; b >= 0; b--) bits[len++] = (data[k] >> b) & 1;
    /* the CRC over the 19 + 8n bits after SOF... as busload: over the value's bytes, leading zeros padded */
    int vbits = 19 + 8 * n, nbytes = (vbits + 7) / 8; uint8_t packed[16] = {0};
    for (int k = 0; k < vbits; k++) {
        int pos = (nbytes * 8 - vbits) + k;
        if (bits[k]) packed[pos / 8] |= (uint8_t)(0x80 >> (pos % 8));
    }
    unsigned crc = crc15(packed, nbytes);
    for (int b = 14; b >= 0; b--) bits[len++] = (crc >> b) & 1;
    int stuffed = 0, run = 1; uint8_t last = bits[0];
    for (int k = 1; k < len; k++) {
        if (bits[k] == last) {
            if (++run == 5) { stuffed++; last = !last; run = 1; }   /* the stuff bit starts the next run */
        } else { last = bits[k]; run = 1; }
    }
    return 47 + 8 * n + stuffed;
}
static int frame_bits_of(uint32_t id, uint8_t flags, int dlc, const uint8_t *data) {
    if (flags & FLAG_ERROR) return ERROR_FRAME_BITS;
    if (flags & (FLAG_EXTENDED | FLAG_REMOTE)) {
        int n = (flags & FLAG_REMOTE) ? 0 : dlc;
        return 47 + 8 * n + (34 + 8 * n - 1) / 4 + ((flags & FLAG_EXTENDED) ? 20 : 0);
    }
    return stuffed_bits(id & 0x7FF, dlc, data);
}
int sh_frame_bits(uint32_t id, int flags, int dlc, const uint8_t *data) { return frame_bits_of(id, (uint8_t)flags, dlc, data); }

/* ------------------------------------------------------------------------------------------ deliveries heap */
static int before(const Delivery *a, const Delivery *b) { return a->due < b->due || (a->due == b->due && a->seq < b->seq); }
static void heap_push(Host *h, const Delivery *d) {
    if (h->n_heap >= MAX_DELIVERIES) { h->wires[d->wire].stats[7] += 1; return; }
    int i = h->n_heap++; h->heap[i] = *d;
    while (i > 0) {
        int p = (i - 1) / 2;
        if (!before(&h->heap[i], &h->heap[p])) break;
        Delivery t = h->heap[i]; h->heap[i] = h->heap[p]; h->heap[p] = t; i = p;
    }
}
static void heap_pop(Host *h) {
    h->heap[0] = h->heap[--h->n_heap]; int i = 0;
    for (;;) { int l = 2 * i + 1, r = l + 1, m = i;
        if (l < h->n_heap && before(&h->heap[l], &h->heap[m])) m = l;
        if (r < h->n_heap && before(&h->heap[r], &h->heap[m])) m = r;
        if (m == i) break;
        Delivery t = h->heap[i]; h->heap[i] = h->heap[m]; h->heap[m] = t; i = m;
    }
}

static void pack_dgram(uint8_t *out, uint8_t flags, uint8_t dlc, uint32_t id, double s1, double s2, const uint8_t *data) {
    memset(out, 0, DGRAM);
    out[0] = 'F'; out[1] = flags; out[2] = dlc;
    memcpy(out + 4, &id, 4); memcpy(out + 8, &s1, 8); memcpy(out + 16, &s2, 8); memcpy(out + 24, data, 8);
}

/* ------------------------------------------------------------------------------------------ the plant */
static void record_truth(Host *h, double wire_time, int motor) {
    pthread_mutex_lock(&h->lock);
    int slot = (h->truth_head + h->truth_count) % TRUTH_CAPACITY;
    if (h->truth_count == TRUTH_CAPACITY) { h->truth_head = (h->truth_head + 1) % TRUTH_CAPACITY; h->counters[C_TRUTH_LOST]++; }
    else h->truth_count++;
    double *t = h->truth[slot];
    const double *o = h->out;   /* motor_angle, motor_velocity, joint_angle, joint_velocity, belt_torque, applied */
    t[0] = h->plant_time;
    for (int i = 0; i < N_JOINTS; i++) {
        t[1 + i] = o[8 + i]; t[5 + i] = o[12 + i]; t[9 + i] = o[16 + i];
        t[13 + i] = o[i]; t[17 + i] = o[4 + i]; t[21 + i] = o[20 + i];
    }
    t[25] = wire_time; t[26] = motor;
    pthread_mutex_unlock(&h->lock);
}

static double reading(Motor *m, double mu) {
    if (!m->powered) {                      /* power-up: the turn count starts at 0, or -1 above pi/2 */
        m->powered = 1;
        if (!m->c.has_offset) m->power_offset = 0.0;
        else {
            double rotor = m->c.gear_ratio * m->c.wiring * mu;
            double single = fmod(rotor + m->c.offset, TWO_PI);
            if (single < 0) single += TWO_PI;
            double first = single - (single > M_PI / 2 ? TWO_PI : 0.0);
            m->power_offset = first / m->c.gear_ratio - m->c.wiring * mu;
        }
    }
    return m->c.wiring * mu + m->power_offset;
}
static double law_torque(Motor *m, double mu, double dmu) {
    if (!m->enabled) return 0.0;
    double zeta = m->cmd[2] * (m->cmd[0] - reading(m, mu)) + m->cmd[3] * (m->cmd[1] - m->c.wiring * dmu) + m->cmd[4];
    double lim = m->c.torque_limit;
    return zeta > lim ? lim : (zeta < -lim ? -lim : zeta);
}
static void set_law(Host *h) {
    for (int i = 0; i < h->n_motors && i < N_JOINTS; i++) {
        Motor *m = &h->motors[i]; double *L = h->law;
        if (!m->enabled) { L[i] = L[4 + i] = L[8 + i] = L[12 + i] = L[16 + i] = 0.0; continue; }
        int w = m->c.wiring;
        L[i] = w * m->cmd[4]; L[4 + i] = w * (m->cmd[0] - m->power_offset); L[8 + i] = w * m->cmd[1];
        L[12 + i] = m->cmd[2]; L[16 + i] = m->cmd[3];
    }
}
static void plant_step(Host *h, double dt) {
    set_law(h);
    h->set_real(h->component, h->in_vr, N_LAW, h->law);
    h->do_step(h->component, h->plant_time, dt, 1);
    h->plant_time += dt;
    h->get_real(h->component, h->out_vr, N_OUT, h->out);
    h->counters[C_SEGMENTS]++;
    for (int i = 0; i < h->n_motors && i < N_JOINTS; i++) {
        Motor *m = &h->motors[i];
        if (m->c.timeout_s > 0 && h->plant_time - m->cmd_time > m->c.timeout_s * (1 + 1e-12)
            && (m->cmd[0] != 0 || m->cmd[1] != 0 || m->cmd[2] != 0 || m->cmd[3] != 0 || m->cmd[4] != 0)) {
            memset(m->cmd, 0, sizeof m->cmd);            /* zero_commands: limp until the next command */
            h->counters[C_TIMEOUTS]++;
        }
        if (h->peak_current_torque) {
            double applied = m->c.wiring * h->out[20 + i], now = law_torque(m, h->out[i], h->out[4 + i]);
            if (applied > m->peak_torque) m->peak_torque = applied;
            if (now > m->peak_torque) m->peak_torque = now;
        }
    }
}
/* integrate to plant time t: split at the grid and at the motors' CAN-timeout instants */
static void advance_to(Host *h, double t) {
    while (h->plant_time < t - 1e-12) {
        double next = (floor(h->plant_time / h->grid_s + 1e-9) + 1.0) * h->grid_s;
        if (next > t) next = t;
        for (int i = 0; i < h->n_motors; i++) {
            Motor *m = &h->motors[i];
            double expiry = m->cmd_time + m->c.timeout_s * (1 + 2e-12);
            if (m->c.timeout_s > 0 && expiry > h->plant_time + 1e-12 && expiry < next) next = expiry;
        }
        plant_step(h, next - h->plant_time);
    }
}

/* ------------------------------------------------------------------------------------------ the wires */
static void enqueue(Host *h, int w, int sender, uint32_t id, uint8_t flags, uint8_t dlc, double arrival, const uint8_t *data);

static void broadcast(Host *h, int w, int sender, const uint8_t *dgram_in, double start, double end, int to_motors) {
    Wire *wr = &h->wires[w];
    for (int k = 0; k < wr->n_nodes; k++) {
        Node *n = &wr->nodes[k];
        if (k == sender || !n->hello || n->fd < 0) continue;
        Delivery d; d.wire = w; d.node = k; d.seq = ++h->seq; memcpy(d.dgram, dgram_in, DGRAM);
        if (n->local) d.due = start;
        else { d.due = end + n->latency; if (n->latency > 0) memcpy(d.dgram + 16, &d.due, 8); }
        heap_push(h, &d);
    }
    if (to_motors) {
        Delivery d; d.wire = w; d.node = -1; d.seq = ++h->seq; d.due = end; memcpy(d.dgram, dgram_in, DGRAM);
        heap_push(h, &d);
    }
}

static void enqueue(Host *h, int w, int sender, uint32_t id, uint8_t flags, uint8_t dlc, double arrival, const uint8_t *data) {
    Wire *wr = &h->wires[w];
    if (wr->kind == 1) {                    /* socketcan: the kernel is the wire */
        struct can_frame f; memset(&f, 0, sizeof f);
        f.can_id = id | ((flags & FLAG_EXTENDED) ? CAN_EFF_FLAG : 0) | ((flags & FLAG_ERROR) ? CAN_ERR_FLAG : 0);
        f.can_dlc = dlc; memcpy(f.data, data, 8);
        if (write(wr->listener, &f, sizeof f) == (ssize_t)sizeof f && sender < 0) h->counters[C_REPLIES]++;
        return;
    }
    if (flags & FLAG_ERROR) {               /* not arbitrated: everyone sees it at once */
        wr->stats[1] += 1;
        double now = host_now(h), end = arrival > now ? arrival : now;
        uint8_t dg[DGRAM]; pack_dgram(dg, flags, dlc, id, end, end, data);
        broadcast(h, w, sender, dg, end, end, 0);
        return;
    }
    if (wr->n_pending >= MAX_PENDING) { wr->stats[7] += 1; return; }
    Pending *p = &wr->pending[wr->n_pending++];
    p->arrival = arrival; p->seq = ++h->seq; p->sender = sender; p->id = id; p->flags = flags; p->dlc = dlc;
    memcpy(p->data, data, 8);
}

static void prio(const Pending *p, uint32_t out[3]) {
    if (p->flags & FLAG_EXTENDED) { out[0] = p->id >> 18; out[1] = 1; out[2] = p->id & 0x3FFFF; }
    else { out[0] = p->id; out[1] = 0; out[2] = 0; }
}
static int wins(const Pending *a, const Pending *b) {
    uint32_t pa[3], pb[3]; prio(a, pa); prio(b, pb);
    for (int k = 0; k < 3; k++) if (pa[k] != pb[k]) return pa[k] < pb[k];
    if (a->arrival != b->arrival) return a->arrival < b->arrival;
    return a->seq < b->seq;
}
/* decide the frames of wire w that start at or before now and before motors_due (a motor may still answer then) */
static int arbitrate(Host *h, int w, double now, double motors_due) {
    Wire *wr = &h->wires[w]; int decided = 0;
    while (wr->n_pending) {
        double first = wr->pending[0].arrival;
        for (int k = 1; k < wr->n_pending; k++) if (wr->pending[k].arrival < first) first = wr->pending[k].arrival;
        double start = wr->free_at > first ? wr->free_at : first;
        if (start > now || start >= motors_due) break;
        int best = -1;
        for (int k = 0; k < wr->n_pending; k++)
            if (wr->pending[k].arrival <= start && (best < 0 || wins(&wr->pending[k], &wr->pending[best]))) best = k;
        Pending p = wr->pending[best];
        wr->pending[best] = wr->pending[--wr->n_pending];
        double duration = frame_bits_of(p.id, p.flags, p.dlc, p.data) / (double)wr->bitrate, end = start + duration;
        wr->free_at = end;
        wr->stats[0] += 1; wr->stats[2] += duration;
        if (start - p.arrival > wr->stats[3]) wr->stats[3] = start - p.arrival;
        if (p.sender < 0 && !(p.flags & FLAG_ERROR)) {   /* a reply: its start after what it answers, in us */
            int us = (int)((start - p.arrival) * 1e6); h->reply_wait_us[us < 0 ? 0 : (us > 1000 ? 1000 : us)]++;
        }
        uint8_t dg[DGRAM]; pack_dgram(dg, p.flags, p.dlc, p.id, start, end, p.data);
        int to_motors = p.sender >= 0 && h->n_motors > 0;
        broadcast(h, w, p.sender, dg, start, end, to_motors);
        if (to_motors && end < motors_due) motors_due = end;   /* what follows waits for the motor's answer */
        decided++;
    }
    return decided;
}

static void drop_node(Wire *wr, int k) {
    if (wr->nodes[k].fd >= 0) close(wr->nodes[k].fd);
    wr->nodes[k].fd = -1; wr->nodes[k].hello = 0;
    for (int j = 0; j < wr->n_pending; j++)
        if (wr->pending[j].sender == k) { wr->pending[j] = wr->pending[--wr->n_pending]; j--; }
}

static void read_node(Host *h, int w, int k) {
    Wire *wr = &h->wires[w]; Node *n = &wr->nodes[k]; uint8_t buf[DGRAM];
    for (;;) {
        ssize_t got = recv(n->fd, buf, sizeof buf, MSG_DONTWAIT);
        if (got < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return;
        if (got != DGRAM) { drop_node(wr, k); return; }
        uint8_t kind = buf[0], flags = buf[1], dlc = buf[2]; uint32_t id; double stamp;
        memcpy(&id, buf + 4, 4); memcpy(&stamp, buf + 8, 8);
        if (kind == 'H') {
            uint32_t bitrate; memcpy(&bitrate, buf + 4, 4);
            if (bitrate && (int)bitrate != wr->bitrate) {
                char reason[220]; wr->stats[6] += 1;
                int len = snprintf(reason, sizeof reason, "Rbitrate %u differs from the wire's %d", bitrate, wr->bitrate);
                if (send(n->fd, reason, len, MSG_DONTWAIT) < 0) { /* the node learns it from the close */ }
                drop_node(wr, k); return;
            }
            n->local = buf[1] != 0; n->latency = n->local ? 0.0 : wr->latency; n->hello = 1;
            uint8_t welcome[DGRAM] = {0}; welcome[0] = 'W'; uint32_t br = wr->bitrate; memcpy(welcome + 4, &br, 4);
            if (send(n->fd, welcome, DGRAM, MSG_DONTWAIT) != DGRAM) { drop_node(wr, k); return; }
            continue;
        }
        if (kind != 'F' || !n->hello || dlc > 8) { drop_node(wr, k); return; }
        enqueue(h, w, k, id, flags, dlc, stamp + n->latency, buf + 24);
    }
}

static void accept_node(Wire *wr) {
    int fd = accept4(wr->listener, NULL, NULL, SOCK_NONBLOCK | SOCK_CLOEXEC);
    if (fd < 0) return;
    int size = 1 << 16; setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &size, sizeof size);
    int k;
    for (k = 0; k < wr->n_nodes; k++) if (wr->nodes[k].fd < 0) break;
    if (k == MAX_NODES) { close(fd); return; }
    if (k == wr->n_nodes) wr->n_nodes++;
    wr->nodes[k].fd = fd; wr->nodes[k].hello = 0; wr->nodes[k].local = 0; wr->nodes[k].latency = 0;
}

/* ------------------------------------------------------------------------------------------ the motors */
static int64_t to_uint(double x, const double r[2], int bits) {   /* math_ops.c float_to_uint: truncated, not clamped */
    double u = (x - r[0]) * (double)((1 << bits) - 1) / (r[1] - r[0]);
    if (!(u > -9e18 && u < 9e18)) return 0;
    return (int64_t)u;
}
static double to_float(int u, const double r[2], int bits) { return r[0] + u * ((r[1] - r[0]) / (double)((1 << bits) - 1)); }

static void reply(Host *h, int i, double sample_time) {
    Motor *m = &h->motors[i]; Faults *f = &h->faults; Wire *wr = &h->wires[m->c.wire];
    if (f->silent_motors & (1u << i)) { h->counters[C_SILENCED]++; return; }
    if (f->drop_fraction > 0 && uniform(h) < f->drop_fraction) { h->counters[C_DROPPED]++; return; }
    double mu = h->out[i], dmu = h->out[4 + i];
    double torque = (h->peak_current_torque && m->c.peak_current) ? m->peak_torque : law_torque(m, mu, dmu);
    double p = reading(m, mu), v = m->c.wiring * dmu;
    int64_t pi = to_uint(p, m->c.p_range, 16), vi = to_uint(v, m->c.v_range, 12), ti = to_uint(torque, m->c.t_range, 12);
    uint8_t d[8] = {0}; int dlc = m->c.reply_bytes;
    d[0] = m->c.can_id & 0xFF; d[1] = (pi >> 8) & 0xFF; d[2] = pi & 0xFF; d[3] = (vi >> 4) & 0xFF;
    d[4] = (((vi & 0xF) << 4) + (ti >> 8)) & 0xFF; d[5] = ti & 0xFF;
    if (dlc == 7) d[6] = to_uint(h->supply_voltage_V, (double[2]){0.0, 40.0}, 8) & 0xFF;
    else if (dlc == 8) { d[6] = ((int)lround(h->temperature_C) + 40) & 0xFF; d[7] = 0; }
    if (f->out_of_range_fraction > 0 && uniform(h) < f->out_of_range_fraction) { h->counters[C_OUT_OF_RANGE]++; d[1] = d[2] = 0xFF; }
    if (f->unknown_id_fraction > 0 && uniform(h) < f->unknown_id_fraction) { h->counters[C_UNKNOWN_ID]++; d[0] = wr->unused_id; }
    if (f->corrupt_fraction > 0 && uniform(h) < f->corrupt_fraction) {
        h->counters[C_CORRUPTED]++; h->corrupt_toggle = !h->corrupt_toggle;
        if (h->corrupt_toggle) dlc = 3; else d[1] ^= 0x80;
    }
    double arrival = sample_time;
    if (f->delay_s > 0) { h->counters[C_DELAYED]++; arrival += f->delay_s; }
    if (f->bus_off & (1u << m->c.wire)) return;
    enqueue(h, m->c.wire, -1, h->reply_can_id, 0, (uint8_t)dlc, arrival, d);
    if (wr->kind == 0) h->counters[C_REPLIES]++;
}

/* a frame's end reached the motors of wire w at wire time t_end */
static void motors_frame(Host *h, int w, const uint8_t *dg, double t_end) {
    uint8_t flags = dg[1], dlc = dg[2]; uint32_t id; memcpy(&id, dg + 4, 4); const uint8_t *data = dg + 24;
    h->counters[C_FRAMES]++;
    if (h->faults.bus_off & (1u << w)) { h->counters[C_BUS_OFF_DISCARDED]++; return; }
    int i = -1;
    for (int k = 0; k < h->n_motors; k++) if (h->motors[k].c.wire == w && (uint32_t)h->motors[k].c.can_id == id) i = k;
    if (i < 0 || (flags & (FLAG_ERROR | FLAG_EXTENDED | FLAG_REMOTE)) || dlc != 8) { h->counters[C_IGNORED]++; return; }
    int special = 1;
    for (int k = 0; k < 7; k++) if (data[k] != 0xFF) special = 0;
    special = special && data[7] >= 0xFC && data[7] <= 0xFE;
    if (!h->started && !special) { h->started = 1; h->plant_start = t_end; h->plant_time = 0.0; }
    if (h->started) {                       /* the firmware acts on a frame in its control cycle */
        double t = floor((t_end - h->plant_start) / h->cycle_s + 1e-9) * h->cycle_s;
        if (t < h->plant_time - 1e-12) h->counters[C_LATE_COMMANDS]++;
        else advance_to(h, t);
    }
    Motor *m = &h->motors[i];
    double sample = h->started ? h->plant_start + h->plant_time : t_end;
    reply(h, i, t_end > sample ? t_end : sample);      /* the firmware packs its reply before it unpacks */
    if (h->started) record_truth(h, sample, i);
    if (special) {
        h->counters[C_SPECIAL]++;
        if (data[7] == 0xFC) m->enabled = 1;
        else if (data[7] == 0xFD) m->enabled = 0;
        else m->power_offset = -m->c.wiring * h->out[i], m->powered = 1;     /* set zero */
        return;
    }
    h->counters[C_COMMANDS]++;
    double torque_now = law_torque(m, h->out[i], h->out[4 + i]);
    int pi_ = (data[0] << 8) | data[1], vi = (data[2] << 4) | (data[3] >> 4), kpi = ((data[3] & 0xF) << 8) | data[4];
    int kdi = (data[5] << 4) | (data[6] >> 4), ti = ((data[6] & 0xF) << 8) | data[7];
    m->cmd[0] = to_float(pi_, m->c.p_range, 16); m->cmd[1] = to_float(vi, m->c.v_range, 12);
    m->cmd[2] = to_float(kpi, m->c.kp_range, 12); m->cmd[3] = to_float(kdi, m->c.kd_range, 12);
    m->cmd[4] = to_float(ti, m->c.t_range, 12);
    m->cmd_time = h->plant_time;
    m->peak_torque = torque_now;
}

static void apply_faults(Host *h) {
    pthread_mutex_lock(&h->lock);
    int changed = h->faults_changed; h->faults_changed = 0;
    if (changed) {
        if (h->faults_in.seed != h->faults.seed) h->rng = h->faults_in.seed;
        h->faults = h->faults_in;
    }
    pthread_mutex_unlock(&h->lock);
    if (!changed) return;
    Faults *f = &h->faults;
    for (int w = 0; w < h->n_wires; w++) {
        int was = (h->bus_off_seen >> w) & 1, now = (f->bus_off >> w) & 1;
        if (was != now && h->wires[w].kind == 0) {
            uint8_t zeros[8] = {0};
            enqueue(h, w, -1, now ? h->err_busoff : h->err_restarted, FLAG_ERROR, 8, host_now(h), zeros);
        }
    }
    h->bus_off_seen = f->bus_off;
    if (f->blocked_joint != h->blocked_seen && h->have_plant) {
        int flags[N_JOINTS];
        for (int j = 0; j < N_JOINTS; j++) flags[j] = f->blocked_joint == j;
        h->set_boolean(h->component, h->blocked_vr, N_JOINTS, flags);
        h->blocked_seen = f->blocked_joint;
    }
}

/* ------------------------------------------------------------------------------------------ the thread */
static double motors_due(const Host *h) {
    double t = INFINITY;
    for (int k = 0; k < h->n_heap; k++) if (h->heap[k].node < 0 && h->heap[k].due < t) t = h->heap[k].due;
    return t;
}

static int deliver_due(Host *h, double now) {
    int delivered = 0;
    while (h->n_heap && h->heap[0].due <= now) {
        delivered++;
        Delivery d = h->heap[0]; heap_pop(h);
        Wire *wr = &h->wires[d.wire];
        if (d.node < 0) {
            double end; memcpy(&end, d.dgram + 16, 8);
            motors_frame(h, d.wire, d.dgram, end);
            continue;
        }
        Node *n = &wr->nodes[d.node];
        if (n->fd < 0) continue;
        if (!n->local) {
            double late = now - d.due;
            if (late > 1e-4) wr->stats[4] += 1;
            if (late > wr->stats[5]) wr->stats[5] = late;
        }
        if (send(n->fd, d.dgram, DGRAM, MSG_DONTWAIT) < 0 && errno != EAGAIN && errno != EWOULDBLOCK) drop_node(wr, d.node);
    }
    return delivered;
}

static double next_event(Host *h) {
    double t = INFINITY;
    if (h->n_heap) t = h->heap[0].due;
    for (int w = 0; w < h->n_wires; w++) {
        Wire *wr = &h->wires[w];
        if (!wr->n_pending) continue;
        double first = wr->pending[0].arrival;
        for (int k = 1; k < wr->n_pending; k++) if (wr->pending[k].arrival < first) first = wr->pending[k].arrival;
        double start = wr->free_at > first ? wr->free_at : first;
        if (start < t) t = start;
    }
    if (h->started && h->have_plant) {      /* the next grid point the idle plant reaches, horizon behind */
        double g = (floor(h->plant_time / h->grid_s + 1e-9) + 1.0) * h->grid_s;
        double due = h->plant_start + g + h->horizon_s;
        if (due < t) t = due;
    }
    return t;
}

static void socketcan_read(Host *h, int w) {
    Wire *wr = &h->wires[w]; struct can_frame f;
    for (;;) {
        ssize_t got = recv(wr->listener, &f, sizeof f, MSG_DONTWAIT);
        if (got != (ssize_t)sizeof f) return;
        double now = mono();
        uint8_t flags = ((f.can_id & CAN_EFF_FLAG) ? FLAG_EXTENDED : 0) | ((f.can_id & CAN_RTR_FLAG) ? FLAG_REMOTE : 0)
                      | ((f.can_id & CAN_ERR_FLAG) ? FLAG_ERROR : 0);
        uint32_t id = f.can_id & ((f.can_id & CAN_EFF_FLAG) ? CAN_EFF_MASK : CAN_SFF_MASK);
        uint8_t dg[DGRAM]; pack_dgram(dg, flags, f.can_dlc, id, now, now, f.data);
        wr->stats[0] += 1;
        motors_frame(h, w, dg, now);
    }
}

static void *run(void *arg) {
    Host *h = arg;
    pthread_setname_np(pthread_self(), "beltarm-simhost");
    struct pollfd fds[1 + MAX_WIRES * (1 + MAX_NODES)];
    int owner_w[1 + MAX_WIRES * (1 + MAX_NODES)], owner_n[1 + MAX_WIRES * (1 + MAX_NODES)];
    while (!h->stopping) {
        int n = 0;
        fds[n].fd = h->wake[0]; fds[n].events = POLLIN; owner_w[n] = -1; n++;
        for (int w = 0; w < h->n_wires; w++) {
            Wire *wr = &h->wires[w];
            fds[n].fd = wr->listener; fds[n].events = POLLIN; owner_w[n] = w; owner_n[n] = -1; n++;
            for (int k = 0; k < wr->n_nodes; k++) if (wr->nodes[k].fd >= 0) {
                fds[n].fd = wr->nodes[k].fd; fds[n].events = POLLIN; owner_w[n] = w; owner_n[n] = k; n++; }
        }
        double t = next_event(h), now = host_now(h);
        if (h->manual_clock && t > now) t = INFINITY;   /* lock-step: nothing happens until the clock moves */
        int timeout_ms = 50;
        struct timespec ts, *tsp = NULL;
        if (isfinite(t)) {                  /* a little late: what falls due together is done in one pass */
            double left = t - now + (h->manual_clock ? 0.0 : WAKE_SLACK_S); if (left < 0) left = 0; if (left > 0.05) left = 0.05;
            ts.tv_sec = (time_t)left; ts.tv_nsec = (long)((left - ts.tv_sec) * 1e9); tsp = &ts;
        } else { ts.tv_sec = 0; ts.tv_nsec = timeout_ms * 1000000L; tsp = &ts; }
        int ready = ppoll(fds, n, tsp, NULL);
        uint64_t busy_from = busy_clock_ns();
        h->counters[C_WAKEUPS]++;
        pthread_mutex_lock(&h->lock);       /* what sh_sync waits for: this pass reads what was sent before */
        uint64_t gen = h->clock_gen; int manual = h->manual_clock; double clock = h->clock;
        pthread_mutex_unlock(&h->lock);
        if (ready > 0 || manual) {
            for (int k = 0; k < n; k++) {
                if (!(fds[k].revents & (POLLIN | POLLHUP | POLLERR)) && !(manual && owner_w[k] >= 0)) continue;
                if (owner_w[k] < 0) { char buf[64]; if (read(h->wake[0], buf, sizeof buf) < 0) { } continue; }
                Wire *wr = &h->wires[owner_w[k]];
                if (owner_n[k] < 0) { if (wr->kind == 1) socketcan_read(h, owner_w[k]); else accept_node(wr); }
                else if (wr->nodes[owner_n[k]].fd == fds[k].fd) read_node(h, owner_w[k], owner_n[k]);
            }
        }
        apply_faults(h);
        now = manual ? clock : mono();      /* lock-step: the clock that came with what this pass read */
        for (int progress = 1; progress;) { /* in wire time: up to the next frame end a motor answers, then on */
            double due = motors_due(h), limit = due < now ? due : now;
            progress = 0;
            for (int w = 0; w < h->n_wires; w++) if (h->wires[w].kind == 0) progress += arbitrate(h, w, now, due);
            progress += deliver_due(h, limit);
        }
        if (h->started && h->have_plant) {  /* the bus idle: the plant follows the clock, horizon behind */
            double behind = now - h->horizon_s - h->plant_start;
            double g = floor(behind / h->grid_s + 1e-9) * h->grid_s;
            if (g > h->plant_time + 1e-12) {
                advance_to(h, g);
                h->counters[C_IDLE_STEPS]++;
                record_truth(h, h->plant_start + h->plant_time, -1);
            }
        }
        h->counters[C_BUSY_NS] += busy_clock_ns() - busy_from;
        pthread_mutex_lock(&h->lock);
        h->done_gen = gen;
        pthread_cond_broadcast(&h->done);
        pthread_mutex_unlock(&h->lock);
    }
    return NULL;
}

/* ------------------------------------------------------------------------------------------ the API */
void *sh_new(double grid_s, double horizon_s, double cycle_s, uint32_t reply_can_id, double temperature_C, double supply_voltage_V,
             int peak_current_torque, uint32_t err_busoff, uint32_t err_restarted) {
    Host *h = calloc(1, sizeof(Host));
    if (!h) return NULL;
    h->grid_s = grid_s; h->horizon_s = horizon_s; h->cycle_s = cycle_s; h->reply_can_id = reply_can_id; h->temperature_C = temperature_C;
    h->supply_voltage_V = supply_voltage_V; h->peak_current_torque = peak_current_torque;
    h->err_busoff = err_busoff; h->err_restarted = err_restarted;
    h->faults.blocked_joint = h->blocked_seen = -1; h->faults_in = h->faults;
    pthread_mutex_init(&h->lock, NULL);
    pthread_cond_init(&h->done, NULL);
    if (pipe2(h->wake, O_NONBLOCK | O_CLOEXEC) != 0) { free(h); return NULL; }
    return h;
}

const char *sh_error(void *hp) { return ((Host *)hp)->error; }

/* kind 0: unixcan socket at path; kind 1: socketcan interface named path. Returns the wire's index or -1. */
int sh_add_wire(void *hp, int kind, const char *path, int bitrate, double latency_s) {
    Host *h = hp;
    if (h->n_wires >= MAX_WIRES || h->running) { snprintf(h->error, sizeof h->error, "too many wires"); return -1; }
    Wire *wr = &h->wires[h->n_wires]; memset(wr, 0, sizeof *wr);
    wr->kind = kind; wr->bitrate = bitrate; wr->latency = latency_s; wr->unused_id = 1;
    snprintf(wr->path, sizeof wr->path, "%s", path);
    if (kind == 0) {
        int fd = socket(AF_UNIX, SOCK_SEQPACKET | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
        struct sockaddr_un a; memset(&a, 0, sizeof a); a.sun_family = AF_UNIX;
        if (strlen(path) >= sizeof a.sun_path) { close(fd); snprintf(h->error, sizeof h->error, "%s: path too long", path); return -1; }
        strcpy(a.sun_path, path);
        if (bind(fd, (struct sockaddr *)&a, sizeof a) != 0) {
            int e = errno;
            if (e == EADDRINUSE) {          /* a stale socket file, or a wire someone hosts */
                int probe = socket(AF_UNIX, SOCK_SEQPACKET, 0);
                int alive = connect(probe, (struct sockaddr *)&a, sizeof a) == 0;
                close(probe);
                if (alive) { close(fd); snprintf(h->error, sizeof h->error, "EADDRINUSE: %s has a wire already", path); return -1; }
                unlink(path);
                if (bind(fd, (struct sockaddr *)&a, sizeof a) == 0) goto bound;
                e = errno;
            }
            close(fd); snprintf(h->error, sizeof h->error, "%s: %s", path, strerror(e)); return -1;
        }
    bound:
        if (listen(fd, 16) != 0) { close(fd); snprintf(h->error, sizeof h->error, "%s: %s", path, strerror(errno)); return -1; }
        wr->listener = fd;
    } else {
        int fd = socket(PF_CAN, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, CAN_RAW);
        if (fd < 0) { snprintf(h->error, sizeof h->error, "socketcan %s: %s", path, strerror(errno)); return -1; }
        struct ifreq ifr; memset(&ifr, 0, sizeof ifr); snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "%s", path);
        if (ioctl(fd, SIOCGIFINDEX, &ifr) != 0) { close(fd); snprintf(h->error, sizeof h->error, "socketcan %s: %s", path, strerror(errno)); return -1; }
        struct sockaddr_can a; memset(&a, 0, sizeof a); a.can_family = AF_CAN; a.can_ifindex = ifr.ifr_ifindex;
        if (bind(fd, (struct sockaddr *)&a, sizeof a) != 0) { close(fd); snprintf(h->error, sizeof h->error, "socketcan %s: %s", path, strerror(errno)); return -1; }
        wr->listener = fd;
    }
    return h->n_wires++;
}

int sh_add_motor(void *hp, const MotorConfig *c) {
    Host *h = hp;
    if (h->n_motors >= MAX_MOTORS || c->wire < 0 || c->wire >= h->n_wires) return -1;
    Motor *m = &h->motors[h->n_motors]; memset(m, 0, sizeof *m);
    m->c = *c; m->cmd_time = -INFINITY; m->peak_torque = -INFINITY;
    Wire *wr = &h->wires[c->wire];
    for (uint32_t id = 1; id < 256; id++) {
        int used = 0;
        for (int k = 0; k <= h->n_motors; k++) if (h->motors[k].c.wire == c->wire && (uint32_t)h->motors[k].c.can_id == id) used = 1;
        if (!used) { wr->unused_id = id; break; }
    }
    return h->n_motors++;
}

int sh_set_plant(void *hp, void *component, void *set_real, void *get_real, void *set_boolean, void *do_step,
                 const unsigned int *in_vr, const unsigned int *out_vr, const unsigned int *blocked_vr) {
    Host *h = hp;
    h->component = component; h->set_real = (SetRealFn)set_real; h->get_real = (GetRealFn)get_real;
    h->set_boolean = (SetBooleanFn)set_boolean; h->do_step = (DoStepFn)do_step;
    memcpy(h->in_vr, in_vr, sizeof h->in_vr); memcpy(h->out_vr, out_vr, sizeof h->out_vr);
    memcpy(h->blocked_vr, blocked_vr, sizeof h->blocked_vr);
    h->have_plant = 1;
    return h->get_real(component, h->out_vr, N_OUT, h->out);
}

int sh_start(void *hp) {
    Host *h = hp;
    if (h->running) return 0;
    h->stopping = 0;
    if (pthread_create(&h->thread, NULL, run, h) != 0) return -1;
    h->running = 1;
    return 0;
}

void sh_set_faults(void *hp, const Faults *f) {
    Host *h = hp;
    pthread_mutex_lock(&h->lock); h->faults_in = *f; h->faults_changed = 1; pthread_mutex_unlock(&h->lock);
    if (write(h->wake[1], "f", 1) < 0) { }
}

void sh_counters(void *hp, uint64_t *out, double *wire_stats, double *plant) {
    Host *h = hp;
    pthread_mutex_lock(&h->lock);
    memcpy(out, h->counters, sizeof h->counters);
    for (int w = 0; w < h->n_wires; w++) memcpy(wire_stats + 8 * w, h->wires[w].stats, 8 * sizeof(double));
    plant[0] = h->started; plant[1] = h->plant_time; plant[2] = h->plant_start;
    int nodes = 0;
    for (int w = 0; w < h->n_wires; w++) for (int k = 0; k < h->wires[w].n_nodes; k++) nodes += h->wires[w].nodes[k].hello && h->wires[w].nodes[k].fd >= 0;
    plant[3] = nodes;
    pthread_mutex_unlock(&h->lock);
}

int sh_wire_nodes(void *hp, int w) {
    Host *h = hp; int nodes = 0;
    pthread_mutex_lock(&h->lock);
    for (int k = 0; k < h->wires[w].n_nodes; k++) nodes += h->wires[w].nodes[k].hello && h->wires[w].nodes[k].fd >= 0;
    pthread_mutex_unlock(&h->lock);
    return nodes;
}

void sh_reply_waits(void *hp, uint64_t *out) {
    Host *h = hp;
    pthread_mutex_lock(&h->lock); memcpy(out, h->reply_wait_us, sizeof h->reply_wait_us); pthread_mutex_unlock(&h->lock);
}

int sh_read_truth(void *hp, double *out, int max) {
    Host *h = hp; int n = 0;
    pthread_mutex_lock(&h->lock);
    while (h->truth_count && n < max) {
        memcpy(out + n * TRUTH_VALUES, h->truth[h->truth_head], sizeof(double) * TRUTH_VALUES);
        h->truth_head = (h->truth_head + 1) % TRUTH_CAPACITY; h->truth_count--; n++;
    }
    pthread_mutex_unlock(&h->lock);
    return n;
}

/* lock-step: from now on the host's clock is t (s, CLOCK_MONOTONIC terms); sh_sync waits until the thread
   has read every frame sent before this call and done everything due up to t */
void sh_set_clock(void *hp, double t) {
    Host *h = hp;
    pthread_mutex_lock(&h->lock); h->manual_clock = 1; h->clock = t; h->clock_gen++; pthread_mutex_unlock(&h->lock);
    if (write(h->wake[1], "c", 1) < 0) { }
}

int sh_sync(void *hp, double timeout_s) {
    Host *h = hp; int rc = 0;
    struct timespec until; clock_gettime(CLOCK_REALTIME, &until);
    double end = until.tv_sec + until.tv_nsec * 1e-9 + timeout_s;
    until.tv_sec = (time_t)end; until.tv_nsec = (long)((end - until.tv_sec) * 1e9);
    pthread_mutex_lock(&h->lock);
    while (h->done_gen < h->clock_gen && rc == 0) rc = pthread_cond_timedwait(&h->done, &h->lock, &until);
    int ok = h->done_gen >= h->clock_gen;
    pthread_mutex_unlock(&h->lock);
    return ok ? 0 : -1;
}

void sh_stop(void *hp) {
    Host *h = hp;
    if (h->running) {
        h->stopping = 1;
        if (write(h->wake[1], "s", 1) < 0) { }
        pthread_join(h->thread, NULL);
        h->running = 0;
    }
}

void sh_free(void *hp) {
    Host *h = hp;
    sh_stop(h);
    for (int w = 0; w < h->n_wires; w++) {
        Wire *wr = &h->wires[w];
        for (int k = 0; k < wr->n_nodes; k++) if (wr->nodes[k].fd >= 0) close(wr->nodes[k].fd);
        if (wr->listener >= 0) close(wr->listener);
        if (wr->kind == 0) unlink(wr->path);
    }
    close(h->wake[0]); close(h->wake[1]);
    pthread_mutex_destroy(&h->lock);
    pthread_cond_destroy(&h->done);
    free(h);
}
