/* timer_probe: how late does a SCHED_FIFO thread wake from an absolute clock_nanosleep here?
 *
 * The question behind it (docs/performance.md, "Where camsim's missed frames come from"):
 * camsim counts a missed frame when it wakes more than a period after its deadline. This is
 * camsim's pacing with nothing else in it: a grid of absolute CLOCK_MONOTONIC deadlines, one
 * clock_nanosleep(TIMER_ABSTIME) per period, optionally `work_us` of arithmetic after each
 * wake (camsim's render). For every wake it records the lateness (wake - deadline, ns) and how
 * long the thread sat runnable on the guest's run queue before it ran (delta of
 * /proc/self/schedstat's run_delay, ns): a late wake with no run-queue delay was not held up
 * by any other guest task, so the delay was in the timer interrupt reaching the (virtual) CPU.
 *
 *   timer_probe SECONDS PERIOD_US WORK_US OUT.bin      (run under chrt -f PRIO)
 *
 * OUT.bin: int64 triples (deadline ns CLOCK_MONOTONIC, lateness ns, run-queue delay ns), one per wake. Built by bench.sh's cc
 * line or by hand: cc -O2 -o build/timer_probe bench/timer_probe.c
 */
#define _GNU_SOURCE
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/prctl.h>
#include <time.h>
#include <unistd.h>

static int64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}

static int64_t run_delay(int fd) {
    char buf[128];
    ssize_t n = pread(fd, buf, sizeof buf - 1, 0);
    if (n <= 0) return -1;
    buf[n] = 0;
    long long a, b;
    if (sscanf(buf, "%lld %lld", &a, &b) != 2) return -1;
    return b;
}

static volatile float sink;

static void work(int64_t us) {
    int64_t end = now_ns() + us * 1000;
    float x = 1.0f;
    while (now_ns() < end)
        for (int i = 0; i < 1000; i++) x = x * 0.999999f + 1e-7f;
    sink = x;
}

int main(int argc, char **argv) {
    if (argc != 5) {
        fprintf(stderr, "usage: %s SECONDS PERIOD_US WORK_US OUT.bin\n", argv[0]);
        return 2;
    }
    double seconds = atof(argv[1]);
    int64_t period = (int64_t)(atof(argv[2]) * 1000);
    int64_t work_us = atoll(argv[3]);
    if (seconds <= 0 || period <= 0 || work_us < 0 || work_us * 1000 >= period) {
        fprintf(stderr, "timer_probe: need SECONDS > 0, PERIOD_US > 0, 0 <= WORK_US < PERIOD_US\n");
        return 2;
    }
    int64_t n = (int64_t)(seconds * 1e9 / period);
    int64_t *rec = calloc((size_t)n * 3, sizeof *rec);
    if (!rec) return 1;
    prctl(PR_SET_TIMERSLACK, 1UL, 0, 0, 0);
    mlockall(MCL_CURRENT | MCL_FUTURE);
    int fd = open("/proc/thread-self/schedstat", O_RDONLY);
    int64_t t = now_ns() + period;
    int64_t rd0 = run_delay(fd);
    for (int64_t k = 0; k < n; k++) {
        struct timespec ts = {t / 1000000000, t % 1000000000};
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL) != 0) {}
        int64_t late = now_ns() - t;
        int64_t rd = run_delay(fd);
        rec[3 * k] = t;
        rec[3 * k + 1] = late;
        rec[3 * k + 2] = rd - rd0;
        rd0 = rd;
        if (work_us) work(work_us);
        t += period;
        int64_t now = now_ns();
        if (now > t) t += ((now - t) / period + 1) * period;  /* skip missed slots, as camsim */
    }
    FILE *f = fopen(argv[4], "wb");
    if (!f || fwrite(rec, sizeof *rec, (size_t)n * 3, f) != (size_t)n * 3) {
        perror(argv[4]);
        return 1;
    }
    fclose(f);
    return 0;
}
