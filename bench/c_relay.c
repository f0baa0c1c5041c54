/* The floor for bench/bench_streams.py: the same relay as bench/py_relay.py in plain C.
 *
 *   c_relay HOPS NELEM FRAMES RATE_HZ OUT_FILE
 *
 * HOPS+1 processes (fork): a source, HOPS-1 relays, a sink. Hop i is a frame of NELEM float32
 * plus a seqlocked stamp in shared memory (a file in /dev/shm) and a named POSIX semaphore
 * posted by its writer. Each relay waits, copies its input under the seqlock, writes it to
 * its output carrying the source stamp, and posts. RATE_HZ > 0 paces the source with
 * clock_nanosleep; RATE_HZ = 0 is free-running: the source sends the next frame as soon as
 * the sink has received the previous one (an extra "ack" semaphore, not timed).
 * The sink writes FRAMES int64 latencies (sink receive time - source time, CLOCK_MONOTONIC ns;
 * -1 for a frame it missed) to OUT_FILE. Exit status 0 on success.
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <semaphore.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#define MAXHOPS 16
#define MAXELEM 1024
#define BARRIER() __asm__ __volatile__("" ::: "memory")

typedef struct {
    volatile uint64_t seq, cnt, write_time, source_cnt, source_time;
    uint64_t pad[3];
    float data[MAXELEM];
} hop_t;

static hop_t *hops;
static sem_t *sems[MAXHOPS + 1]; /* sems[i]: posted when hop i is written; sems[HOPS]: ack */
static int nelem;

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static void write_hop(hop_t *h, const float *src, uint64_t scnt, uint64_t stime) {
    uint64_t s = h->seq;
    h->seq = s + 1;
    BARRIER();
    memcpy(h->data, src, sizeof(float) * (size_t)nelem);
    h->cnt = h->cnt + 1;
    h->write_time = now_ns();
    h->source_cnt = scnt;
    h->source_time = stime;
    BARRIER();
    h->seq = s + 2;
}

static void read_hop(const hop_t *h, float *dst, uint64_t *scnt, uint64_t *stime) {
    for (;;) {
        uint64_t s1 = h->seq;
        if (s1 & 1) continue;
        BARRIER();
        memcpy(dst, h->data, sizeof(float) * (size_t)nelem);
        *scnt = h->source_cnt;
        *stime = h->source_time;
        BARRIER();
        if (h->seq == s1) return;
    }
}

static void source(int frames, double rate) {
    float buf[MAXELEM] = {0};
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    long period = rate > 0 ? (long)(1e9 / rate) : 0;
    for (int k = 1; k <= frames; k++) {
        if (period) {
            next.tv_nsec += period;
            while (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        } else if (k > 1) {
            sem_wait(sems[MAXHOPS]);
        }
        buf[0] = (float)k;
        write_hop(&hops[0], buf, (uint64_t)k, now_ns());
        sem_post(sems[0]);
    }
}

static void relay(int i) {
    float buf[MAXELEM];
    uint64_t scnt, stime;
    for (;;) {
        sem_wait(sems[i - 1]);
        read_hop(&hops[i - 1], buf, &scnt, &stime);
        write_hop(&hops[i], buf, scnt, stime);
        sem_post(sems[i]);
    }
}

static int sink(int last, int frames, double rate, const char *out) {
    int64_t *lat = malloc(sizeof(int64_t) * (size_t)frames);
    for (int k = 0; k < frames; k++) lat[k] = -1;
    float buf[MAXELEM];
    uint64_t scnt = 0, stime;
    while (scnt < (uint64_t)frames) {
        sem_wait(sems[last]);
        read_hop(&hops[last], buf, &scnt, &stime);
        uint64_t t = now_ns();
        if (scnt >= 1 && scnt <= (uint64_t)frames) lat[scnt - 1] = (int64_t)(t - stime);
        if (rate <= 0) sem_post(sems[MAXHOPS]);
    }
    FILE *f = fopen(out, "wb");
    if (!f) return 1;
    fwrite(lat, sizeof(int64_t), (size_t)frames, f);
    fclose(f);
    free(lat);
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 6) { fprintf(stderr, "usage: c_relay HOPS NELEM FRAMES RATE_HZ OUT_FILE\n"); return 1; }
    int nhops = atoi(argv[1]), frames = atoi(argv[3]);
    nelem = atoi(argv[2]);
    double rate = atof(argv[4]);
    if (nhops < 1 || nhops >= MAXHOPS || nelem < 1 || nelem > MAXELEM || frames < 1) {
        fprintf(stderr, "c_relay: HOPS in 1..%d, NELEM in 1..%d, FRAMES >= 1\n", MAXHOPS - 1, MAXELEM);
        return 1;
    }
    char shm_name[64], sem_names[MAXHOPS + 1][64];
    snprintf(shm_name, sizeof shm_name, "/plwfs.cbench.%d", (int)getpid());
    int fd = shm_open(shm_name, O_CREAT | O_EXCL | O_RDWR, 0600);
    if (fd < 0 || ftruncate(fd, (off_t)(sizeof(hop_t) * (size_t)nhops)) != 0) { perror("shm"); return 1; }
    hops = mmap(NULL, sizeof(hop_t) * (size_t)nhops, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    shm_unlink(shm_name); /* the mapping lives on; nothing is left behind even on a crash */
    for (int i = 0; i <= MAXHOPS; i++) {
        if (i >= nhops && i != MAXHOPS) continue;
        snprintf(sem_names[i], sizeof sem_names[i], "/plwfs.cbench.%d.%d", (int)getpid(), i);
        sems[i] = sem_open(sem_names[i], O_CREAT | O_EXCL, 0600, 0);
        if (sems[i] == SEM_FAILED) { perror("sem_open"); return 1; }
        sem_unlink(sem_names[i]);
    }
    pid_t pids[MAXHOPS + 1];
    for (int i = 1; i < nhops; i++)
        if ((pids[i] = fork()) == 0) { relay(i); _exit(0); }
    pid_t psink = fork();
    if (psink == 0) _exit(sink(nhops - 1, frames, rate, argv[5]));
    usleep(100000); /* let every process reach its first wait */
    pid_t psrc = fork();
    if (psrc == 0) { source(frames, rate); _exit(0); }
    int status = 0;
    waitpid(psink, &status, 0);
    kill(psrc, SIGKILL);
    waitpid(psrc, NULL, 0);
    for (int i = 1; i < nhops; i++) { kill(pids[i], SIGKILL); waitpid(pids[i], NULL, 0); }
    return WIFEXITED(status) ? WEXITSTATUS(status) : 1;
}
