/*
 * The Linux plant's bottleneck: a userspace router queue on a TUN device (docs/plant.md,
 * "The Linux model").  Built by aqm_plant/linux_net.py with the system C compiler on first
 * use; two modes:
 *
 *   linux_dataplane netns-exec PPID -- COMMAND ...
 *       die with the parent (PR_SET_PDEATHSIG), enter a new network namespace (unshare),
 *       exec COMMAND: how the senders' and the receivers' processes start.
 *   linux_dataplane dataplane PPID CTRL_FD TUN_NAME BUFFER MTU C TP SEED DROP_ABOVE RT_PRIO CPU
 *       the same start, then: create the TUN device, and run the data plane.
 *   linux_dataplane sizes
 *       print the sizes of the messages (the tests compare them with linux_net.py's).
 *
 * The data plane, per packet read from the TUN device (the forward data path, routed into it
 * by policy routing in the router's namespace): one uniform draw; overflow drop when BUFFER
 * packets are waiting; else a congestion signal with the probability p in force (RED's
 * spacing by the marking code, as the packet model's queue disc): an ECT packet is marked CE
 * (p <= DROP_ABOVE), a not-ECT one dropped; then FIFO.  The link serves the head at C
 * packets of MTU bytes per second (a packet of L bytes takes L / (C MTU) s), then holds it
 * for Tp (in order) and writes it back into the TUN device, whence the kernel forwards it
 * to the receivers.  ACKs never come here.
 *
 * Timing: the service keeps its ideal schedule (a departure is due at the ideal end of its
 * service, not at the moment the loop noticed the previous one); a departure later than one
 * full-packet slot resynchronises the schedule to now and counts the missed slots as lost
 * (the link was stalled, its capacity is gone, nothing is served in a burst to make up).
 * Samples are taken at t0 + k T exactly (every one: after a stall the missed ones are sent
 * at once, each with its lateness).  SCHED_FIFO and a CPU pin when RT_PRIO > 0 and allowed.
 *
 * Control (the parent, over the SOCK_SEQPACKET socket CTRL_FD): struct cmd; samples back:
 * struct sample.  EOF on CTRL_FD ends the process.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <linux/if.h>
#include <linux/if_tun.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#define MAX_PACKET 2048

enum { CMD_SET_P = 1, CMD_SET_RATE = 2, CMD_SET_TP = 3, CMD_START = 4 };
enum { MSG_READY = 100, MSG_SAMPLE = 101 };
enum { MARK_INDEPENDENT = 0, MARK_BELOW = 1, MARK_COUNT = 2, MARK_WAIT = 3, MARK_FORCED = 4 };

struct cmd {            /* parent -> data plane */
    int32_t type;
    int32_t code;       /* CMD_SET_P: the marking code */
    double value;       /* p, C [packets/s], Tp [s], sample period [s] */
    int64_t t_ns;       /* CMD_START: t0 [CLOCK_MONOTONIC ns] */
};

struct ready {          /* data plane -> parent, once */
    int32_t type;
    int32_t realtime;   /* 1: SCHED_FIFO granted */
    int32_t pinned;     /* the CPU it is pinned to, -1: none */
    int32_t pid;
};

struct sample {         /* data plane -> parent, one per sample period */
    int32_t type;
    int32_t marking;
    int64_t index;            /* k: the sample at t0 + k T */
    int64_t tick_late_ns;     /* when it was taken - t0 - k T */
    int64_t q;                /* packets waiting (not the one in service) */
    double p;
    double C, Tp;
    int64_t arrivals, ect_arrivals, marks, early_drops, overflow_drops, departures, departed_bytes;
    int64_t lost_slots;
    int64_t busy_ns;          /* time the link spent serving, exact at the tick */
    int64_t sojourn_ns;       /* sum over departures of (service start - arrival) */
    int64_t q_integral;       /* integral of q [packet ns] */
    int64_t late_sum_ns;      /* sum over departures of their lateness */
    int64_t late_max_ns;      /* the largest departure lateness since the previous sample */
    int64_t released, write_errors, reads;
};

struct slot {
    int64_t arrival;    /* ns */
    int64_t release;    /* ns: when it leaves the delay line */
    int32_t len;
    int32_t next;
    unsigned char data[MAX_PACKET];
};

static struct slot *pool;
static int32_t pool_cap, free_head = -1;
static int32_t q_head = -1, q_tail = -1, d_head = -1, d_tail = -1;

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

static void die(const char *what)
{
    fprintf(stderr, "linux_dataplane: %s: %s\n", what, strerror(errno));
    exit(1);
}

/* die with the parent (checked against a parent that died before the prctl), new netns */
static void enter_new_netns(const char *ppid_text)
{
    pid_t ppid = (pid_t)atol(ppid_text);
    if (prctl(PR_SET_PDEATHSIG, SIGKILL) != 0)
        die("prctl(PR_SET_PDEATHSIG)");
    if (getppid() != ppid)
        exit(1);
    if (unshare(CLONE_NEWNET) != 0)
        die("unshare(CLONE_NEWNET)");
}

static int32_t slot_alloc(void)
{
    if (free_head < 0) {
        int32_t old = pool_cap, cap = pool_cap ? 2 * pool_cap : 1024;
        struct slot *p = realloc(pool, (size_t)cap * sizeof *pool);
        if (!p)
            die("realloc");
        pool = p;
        pool_cap = cap;
        for (int32_t i = cap - 1; i >= old; i--) {
            pool[i].next = free_head;
            free_head = i;
        }
    }
    int32_t i = free_head;
    free_head = pool[i].next;
    pool[i].next = -1;
    return i;
}

static void slot_free(int32_t i)
{
    pool[i].next = free_head;
    free_head = i;
}

static void push(int32_t *head, int32_t *tail, int32_t i)
{
    pool[i].next = -1;
    if (*tail >= 0)
        pool[*tail].next = i;
    else
        *head = i;
    *tail = i;
}

static int32_t pop(int32_t *head, int32_t *tail)
{
    int32_t i = *head;
    *head = pool[i].next;
    if (*head < 0)
        *tail = -1;
    return i;
}

static uint64_t rng_state;
static double uniform01(void)   /* splitmix64 */
{
    uint64_t z = (rng_state += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    z ^= z >> 31;
    return (double)(z >> 11) * (1.0 / 9007199254740992.0);
}

static void ipv4_checksum(unsigned char *h)
{
    int ihl = (h[0] & 0x0f) * 4;
    uint32_t sum = 0;
    h[10] = h[11] = 0;
    for (int i = 0; i < ihl; i += 2)
        sum += (uint32_t)(h[i] << 8 | h[i + 1]);
    while (sum >> 16)
        sum = (sum & 0xffff) + (sum >> 16);
    sum = ~sum & 0xffff;
    h[10] = (unsigned char)(sum >> 8);
    h[11] = (unsigned char)(sum & 0xff);
}

/* the router's state */
static double p_now, drop_above, rate_C, Tp_s;
static int marking = MARK_INDEPENDENT;
static int64_t red_count = -1;
static int64_t buffer_pkts, mtu;
static int64_t q_len, serving = -1, serve_start, busy_until, link_free, last_release;
static struct sample acc;      /* the cumulative counters */
static double lost_slots_exact; /* the stalls' lost service time in slots, fractions kept */
static int64_t busy_done_ns, q_changed_at;

/* RED's per-packet decision (Floyd's count, ns-3's wait) or an independent draw */
static int signal_now(double u)
{
    if (marking == MARK_INDEPENDENT)
        return u < p_now;
    if (marking == MARK_BELOW || q_len <= 1) {
        red_count = -1;
        return 0;
    }
    if (marking == MARK_FORCED) {
        red_count = 0;
        return 1;
    }
    red_count++;
    double cp = (double)red_count * p_now, pa;
    if (marking == MARK_WAIT)
        pa = cp < 1.0 ? 0.0 : (cp < 2.0 ? p_now / (2.0 - cp) : 1.0);
    else
        pa = cp < 1.0 ? p_now / (1.0 - cp) : 1.0;
    if (u < pa) {
        red_count = 0;
        return 1;
    }
    return 0;
}

static int64_t service_ns(int32_t len)
{
    return (int64_t)((double)len / ((double)mtu * rate_C) * 1e9 + 0.5);
}

static void q_change(int64_t t, int64_t dq)
{
    acc.q_integral += q_len * (t - q_changed_at);
    q_changed_at = t;
    q_len += dq;
}

static void start_service(int64_t start)
{
    int32_t i = pop(&q_head, &q_tail);
    if (start < pool[i].arrival)
        start = pool[i].arrival;
    q_change(start > q_changed_at ? start : q_changed_at, -1);
    acc.sojourn_ns += start - pool[i].arrival;
    serving = i;
    serve_start = start;
    busy_until = start + service_ns(pool[i].len);
}

static void on_arrival(int64_t now, unsigned char *buf, int32_t len)
{
    acc.arrivals++;
    double u = uniform01();
    int ipv4 = len >= 20 && (buf[0] >> 4) == 4;
    int ecn = ipv4 ? (buf[1] & 3) : 0;
    if (ecn)
        acc.ect_arrivals++;
    if (q_len >= buffer_pkts) {
        acc.overflow_drops++;
        return;
    }
    if (signal_now(u)) {
        if (ecn && p_now <= drop_above) {
            if (ecn != 3) {
                buf[1] |= 3;
                ipv4_checksum(buf);
            }
            acc.marks++;
        } else {
            acc.early_drops++;
            return;
        }
    }
    int32_t i = slot_alloc();
    memcpy(pool[i].data, buf, (size_t)len);
    pool[i].len = len;
    pool[i].arrival = now;
    push(&q_head, &q_tail, i);
    q_change(now, +1);
    if (serving < 0)
        start_service(now > link_free ? now : link_free);
}

static void departures(int64_t now)
{
    while (serving >= 0 && now >= busy_until) {
        int64_t late = now - busy_until;
        acc.departures++;
        acc.departed_bytes += pool[serving].len;
        acc.late_sum_ns += late;
        if (late > acc.late_max_ns)
            acc.late_max_ns = late;
        busy_done_ns += busy_until - serve_start;
        int64_t rel = busy_until + (int64_t)(Tp_s * 1e9 + 0.5);
        if (rel < last_release)
            rel = last_release;    /* in order, also after Tp falls */
        last_release = rel;
        pool[serving].release = rel;
        push(&d_head, &d_tail, (int32_t)serving);
        serving = -1;
        link_free = busy_until;
        int64_t slot = service_ns((int32_t)mtu);
        if (late > slot) {         /* a stall: resynchronise, the missed slots are lost */
            lost_slots_exact += (double)late / (double)slot;
            acc.lost_slots = (int64_t)lost_slots_exact;   /* each stall's fraction too */
            link_free = now;
        }
        if (q_head >= 0)
            start_service(link_free);
    }
}

static void releases(int tun, int64_t now)
{
    while (d_head >= 0 && now >= pool[d_head].release) {
        int32_t i = pop(&d_head, &d_tail);
        if (write(tun, pool[i].data, (size_t)pool[i].len) != pool[i].len)
            acc.write_errors++;
        acc.released++;
        slot_free(i);
    }
}

static void take_sample(int ctrl, int64_t index, int64_t tick, int64_t now)
{
    struct sample s = acc;
    s.type = MSG_SAMPLE;
    s.marking = marking;
    s.index = index;
    s.tick_late_ns = now - tick;
    s.q = q_len;
    s.p = p_now;
    s.C = rate_C;
    s.Tp = Tp_s;
    s.q_integral = acc.q_integral + q_len * (now - q_changed_at);
    s.busy_ns = busy_done_ns + (serving >= 0 ? (now < busy_until ? now : busy_until) - serve_start : 0);
    if (send(ctrl, &s, sizeof s, MSG_DONTWAIT) != (ssize_t)sizeof s && errno != EAGAIN)
        exit(errno == EPIPE || errno == ECONNRESET ? 0 : 1);
    acc.late_max_ns = 0;
}

static int open_tun(const char *name)
{
    int fd = open("/dev/net/tun", O_RDWR | O_NONBLOCK | O_CLOEXEC);
    if (fd < 0)
        die("open /dev/net/tun");
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    ifr.ifr_flags = IFF_TUN | IFF_NO_PI;
    strncpy(ifr.ifr_name, name, IFNAMSIZ - 1);
    if (ioctl(fd, TUNSETIFF, &ifr) != 0)
        die("ioctl(TUNSETIFF)");
    return fd;
}

static int dataplane(char **argv)
{
    int ctrl = atoi(argv[1]);
    const char *tun_name = argv[2];
    buffer_pkts = atoll(argv[3]);
    mtu = atoll(argv[4]);
    rate_C = atof(argv[5]);
    Tp_s = atof(argv[6]);
    rng_state = strtoull(argv[7], NULL, 10) * 0x2545f4914f6cdd1dULL + 1;
    drop_above = atof(argv[8]);
    int prio = atoi(argv[9]), cpu = atoi(argv[10]);
    int tun = open_tun(tun_name);
    struct ready r = {MSG_READY, 0, -1, (int32_t)getpid()};
    if (cpu >= 0) {
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET(cpu, &set);
        if (sched_setaffinity(0, sizeof set, &set) == 0)
            r.pinned = cpu;
    }
    if (prio > 0) {
        struct sched_param sp = {.sched_priority = prio};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0)
            r.realtime = 1;
    }
    prctl(PR_SET_TIMERSLACK, 1UL);
    mlockall(MCL_CURRENT | MCL_FUTURE);
    int size = 4 << 20;
    setsockopt(ctrl, SOL_SOCKET, SO_SNDBUF, &size, sizeof size);
    if (send(ctrl, &r, sizeof r, 0) != (ssize_t)sizeof r)
        die("send ready");
    signal(SIGPIPE, SIG_IGN);

    int started = 0;
    int64_t t0 = 0, period = 0, k = 0, next_tick = 0;
    static unsigned char buf[MAX_PACKET];
    struct pollfd fds[2] = {{.fd = tun, .events = POLLIN}, {.fd = ctrl, .events = POLLIN}};
    q_changed_at = now_ns();
    for (;;) {
        int64_t now = now_ns();
        departures(now);
        releases(tun, now);
        while (started && now >= next_tick) {   /* every sample, late ones at once */
            take_sample(ctrl, k, next_tick, now);
            k++;
            next_tick = t0 + k * period;
        }
        for (int n = 0; n < 256; n++) {         /* arrivals */
            ssize_t len = read(tun, buf, sizeof buf);
            if (len < 0)
                break;
            acc.reads++;
            on_arrival(now_ns(), buf, (int32_t)len);
        }
        for (;;) {                              /* control */
            struct cmd c;
            ssize_t n = recv(ctrl, &c, sizeof c, MSG_DONTWAIT);
            if (n == 0)
                return 0;                       /* the parent closed: the end */
            if (n < 0) {
                if (errno == EAGAIN || errno == EINTR)
                    break;
                return 0;
            }
            if (n != (ssize_t)sizeof c)
                continue;
            if (c.type == CMD_SET_P) {
                p_now = c.value;
                if (c.code != marking)
                    red_count = -1;
                marking = c.code;
            } else if (c.type == CMD_SET_RATE) {
                rate_C = c.value;
            } else if (c.type == CMD_SET_TP) {
                Tp_s = c.value;
            } else if (c.type == CMD_START && !started) {
                started = 1;
                t0 = c.t_ns;
                period = (int64_t)(c.value * 1e9 + 0.5);
                k = 0;
                next_tick = t0;
            }
        }
        now = now_ns();
        int64_t deadline = INT64_MAX;
        if (serving >= 0 && busy_until < deadline)
            deadline = busy_until;
        if (d_head >= 0 && pool[d_head].release < deadline)
            deadline = pool[d_head].release;
        if (started && next_tick < deadline)
            deadline = next_tick;
        struct timespec ts, *tsp = NULL;
        if (deadline != INT64_MAX) {
            int64_t wait = deadline > now ? deadline - now : 0;
            ts.tv_sec = wait / 1000000000LL;
            ts.tv_nsec = wait % 1000000000LL;
            tsp = &ts;
        }
        if (ppoll(fds, 2, tsp, NULL) < 0 && errno != EINTR)
            die("ppoll");
        if (fds[1].revents & (POLLHUP | POLLERR))
            return 0;
    }
}

int main(int argc, char **argv)
{
    if (argc == 2 && strcmp(argv[1], "sizes") == 0) {   /* the message layouts, for the tests */
        printf("%zu %zu %zu\n", sizeof(struct sample), sizeof(struct cmd), sizeof(struct ready));
        return 0;
    }
    if (argc >= 5 && strcmp(argv[1], "netns-exec") == 0 && strcmp(argv[3], "--") == 0) {
        enter_new_netns(argv[2]);
        execvp(argv[4], argv + 4);
        die("exec");
    }
    if (argc == 13 && strcmp(argv[1], "dataplane") == 0) {
        enter_new_netns(argv[2]);
        return dataplane(argv + 2);
    }
    fprintf(stderr, "usage: linux_dataplane netns-exec PPID -- COMMAND ... | dataplane PPID CTRL_FD "
                    "TUN_NAME BUFFER MTU C TP SEED DROP_ABOVE RT_PRIO CPU\n");
    return 2;
}
