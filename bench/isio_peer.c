/* A camera, a DM driver and a probe that use the real libImageStreamIO (milk/CACAO), not the
 * project's code: the other side of the project's ImageStreamIO streams in tests and benchmarks.
 *
 *   isio_peer camera NAME DTYPE NX NY NFRAMES RATE_HZ [READERS [sync|signal [SLICES]]]
 *       create NAME (ImageStreamIO_createIm, DTYPE u16 or f32), wait until READERS (default 0)
 *       semaphores are held (semReadPID), then write NFRAMES frames at RATE_HZ: pixel k of frame
 *       c (cnt0 after the write) = (c * 7 + k) mod 4096; write flag, ImageStreamIO_UpdateIm
 *       (times, cnt0, every semaphore). With "sync", a frame is written only once the readers
 *       took the previous one's post (their semaphores are back to 0; at most 1 s), so that a
 *       reader descheduled on a loaded machine loses no frame. With "signal", the first frame
 *       waits for SIGUSR1 (the reader says it is ready). Prints {"event": "created"}
 *       then {"frames": N, ...}. The stream is left in place (the test removes it).
 *   isio_peer dm NAME NFRAMES TIMEOUT_S STROKE [SEMINDEX [echo]]
 *       a DM driver: open NAME (waiting up to TIMEOUT_S for it), take a semaphore
 *       (ImageStreamIO_getsemwaitindex), print {"event": "ready", "sem": i}, then for each post
 *       (ImageStreamIO_semtimedwait) read the frame untorn (cnt0 and the write flag) and check
 *       it: finite and |v| <= STROKE. Stops after NFRAMES wakes, or TIMEOUT_S with no post.
 *       With "echo", print {"event": "read", "cnt0": c} after each read (a writer's handshake).
 *   isio_peer info NAME [SEMWAIT_S]
 *       open NAME (ImageStreamIO_openIm) and print its metadata as JSON; with SEMWAIT_S also
 *       take a semaphore and wait once for a post (ImageStreamIO_semtimedwait).
 *   isio_peer write NAME VALUE
 *       open NAME (float32) and write one frame of VALUE everywhere (ImageStreamIO_UpdateIm).
 *
 * Build: cc -O2 -o isio_peer isio_peer.c -I INCDIR -L LIBDIR -lImageStreamIO -lpthread -lm
 * Exit status: 0 ok, 1 usage or library error, 2 timeout.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <sched.h>
#include <semaphore.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "ImageStreamIO.h"

#define BARRIER() __asm__ __volatile__("" ::: "memory")

static int64_t ns_of(struct timespec t) { return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec; }

static int64_t now_ns(clockid_t c) {
    struct timespec t;
    clock_gettime(c, &t);
    return ns_of(t);
}

static struct timespec deadline_in(double s) {
    struct timespec t;
    clock_gettime(CLOCK_REALTIME, &t);  /* sem_timedwait's clock */
    int64_t ns = ns_of(t) + (int64_t)(s * 1e9);
    t.tv_sec = ns / 1000000000LL;
    t.tv_nsec = ns % 1000000000LL;
    return t;
}

static int open_waiting(IMAGE *im, const char *name, double timeout_s) {
    char path[512];
    ImageStreamIO_filename(path, sizeof path, name);
    int64_t end = now_ns(CLOCK_MONOTONIC) + (int64_t)(timeout_s * 1e9);
    while (access(path, F_OK) != 0) {
        if (now_ns(CLOCK_MONOTONIC) > end) return 2;
        usleep(2000);
    }
    ImageStreamIO_set_printError(NULL);
    for (int tries = 0; ImageStreamIO_openIm(im, name) != IMAGESTREAMIO_SUCCESS; tries++) {
        if (now_ns(CLOCK_MONOTONIC) > end) return 1;  /* exists but not a valid stream */
        usleep(2000);
    }
    return 0;
}

static int held_semaphores(IMAGE *im) {
    int n = 0;
    for (int i = 0; i < im->md->sem; i++)
        if (im->semReadPID[i] > 0) n++;
    return n;
}

static int pending(IMAGE *im) {  /* a held semaphore still has a post to take */
    for (int i = 0; i < im->md->sem; i++)
        if (im->semReadPID[i] > 0 && ImageStreamIO_semvalue(im, i) > 0) return 1;
    return 0;
}

static int camera(int argc, char **argv) {
    if (argc < 8) return 1;
    const char *name = argv[2];
    int f32 = strcmp(argv[3], "f32") == 0;
    uint32_t size[2] = {(uint32_t)atoi(argv[4]), (uint32_t)atoi(argv[5])};
    long nframes = atol(argv[6]);
    double rate = atof(argv[7]);
    int readers = argc > 8 ? atoi(argv[8]) : 0;
    int sync = argc > 9 && !strcmp(argv[9], "sync");
    int go_signal = argc > 9 && !strcmp(argv[9], "signal");
    /* SLICES > 0: a camera's circular buffer, NX x NY x SLICES with imagetype CIRCULAR_BUFFER; frame c
     * goes into slice (c - 1) % SLICES, which cnt1 then names */
    uint32_t slices = argc > 10 ? (uint32_t)atoi(argv[10]) : 0;
    uint32_t size3[3] = {size[0], size[1], slices};
    sigset_t usr1;
    sigemptyset(&usr1);
    sigaddset(&usr1, SIGUSR1);
    if (go_signal) sigprocmask(SIG_BLOCK, &usr1, NULL);  /* before "created": no signal is lost */
    IMAGE im;
    memset(&im, 0, sizeof im);
    uint8_t atype = f32 ? _DATATYPE_FLOAT : _DATATYPE_UINT16;
    if ((slices ? ImageStreamIO_createIm_gpu(&im, name, 3, size3, atype, -1, 1, IMAGE_NB_SEMAPHORE, 0,
                                             MATH_DATA | CIRCULAR_BUFFER, 0)
                : ImageStreamIO_createIm(&im, name, 2, size, atype, 1, 0, 0)) != IMAGESTREAMIO_SUCCESS) {
        fprintf(stderr, "isio_peer: cannot create %s\n", name);
        return 1;
    }
    printf("{\"event\": \"created\", \"pid\": %d}\n", (int)getpid());
    fflush(stdout);
    int64_t wait_end = now_ns(CLOCK_MONOTONIC) + 600000000000LL;
    while (held_semaphores(&im) < readers) {
        if (now_ns(CLOCK_MONOTONIC) > wait_end) {
            fprintf(stderr, "isio_peer: no reader took a semaphore of %s in 600 s\n", name);
            return 2;
        }
        usleep(1000);
    }
    if (go_signal) {
        int sig;
        sigwait(&usr1, &sig);
    }
    uint64_t n = slices ? im.md->nelement / slices : im.md->nelement;
    int64_t period = (int64_t)(1e9 / rate);
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    int64_t late = 0;
    for (long f = 0; f < nframes; f++) {
        int64_t t = ns_of(next) + period;
        next.tv_sec = t / 1000000000LL;
        next.tv_nsec = t % 1000000000LL;
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
        if (now_ns(CLOCK_MONOTONIC) > t + period) late++;
        for (int64_t end = now_ns(CLOCK_MONOTONIC) + 1000000000LL; sync && f > 0 && pending(&im)
                 && now_ns(CLOCK_MONOTONIC) < end;)
            usleep(20);
        uint64_t c = im.md->cnt0 + 1;
        uint64_t s = slices ? (c - 1) % slices : 0, o = s * n;
        im.md->write = 1;
        BARRIER();
        for (uint64_t k = 0; k < n; k++) {
            uint32_t v = (uint32_t)((c * 7 + k) % 4096);
            if (f32) im.array.F[o + k] = (float)v; else im.array.UI16[o + k] = (uint16_t)v;
        }
        im.md->cnt1 = s;
        BARRIER();
        ImageStreamIO_UpdateIm(&im);  /* writetime, atime, cnt0++, write = 0, post all */
    }
    printf("{\"frames\": %ld, \"cnt0\": %lu, \"late\": %ld}\n", nframes, (unsigned long)im.md->cnt0, (long)late);
    ImageStreamIO_closeIm(&im);
    return 0;
}

static int dm(int argc, char **argv) {
    if (argc < 6) return 1;
    const char *name = argv[2];
    long nframes = atol(argv[3]);
    double timeout = atof(argv[4]);
    double stroke = atof(argv[5]);
    int want = argc > 6 ? atoi(argv[6]) : 1;
    int echo = argc > 7 && !strcmp(argv[7], "echo");
    IMAGE im;
    memset(&im, 0, sizeof im);
    int rc = open_waiting(&im, name, timeout);
    if (rc) {
        fprintf(stderr, "isio_peer: cannot open %s\n", name);
        return rc;
    }
    if (im.md->datatype != _DATATYPE_FLOAT) {
        fprintf(stderr, "isio_peer: %s is not float32\n", name);
        return 1;
    }
    int sem = ImageStreamIO_getsemwaitindex(&im, want);
    ImageStreamIO_semflush(&im, sem);
    uint64_t last = im.md->cnt0, first = 0;  /* before "ready": the writer starts on that line */
    printf("{\"event\": \"ready\", \"sem\": %d, \"cnt0\": %lu}\n", sem, (unsigned long)last);
    fflush(stdout);
    uint64_t n = im.md->nelement;
    float *buf = malloc(n * sizeof(float));
    long wakes = 0, frames = 0, missed = 0, torn_retries = 0, bad = 0, same = 0;
    double max_abs = 0, mean = 0;
    int64_t lat_sum = 0, lat_max = 0;
    while (wakes < nframes) {
        struct timespec dl = deadline_in(timeout);
        if (ImageStreamIO_semtimedwait(&im, sem, &dl) != 0) {
            if (errno == EINTR) continue;
            break;  /* timeout: the loop stopped */
        }
        wakes++;
        uint64_t c;
        for (;;) {
            while (im.md->write) sched_yield();
            c = im.md->cnt0;
            BARRIER();
            memcpy(buf, im.array.F, n * sizeof(float));
            BARRIER();
            if (!im.md->write && im.md->cnt0 == c) break;
            torn_retries++;
        }
        int64_t lat = now_ns(CLOCK_ISIO) - ns_of(im.md->writetime);
        lat_sum += lat;
        if (lat > lat_max) lat_max = lat;
        if (echo) {
            printf("{\"event\": \"read\", \"cnt0\": %lu}\n", (unsigned long)c);
            fflush(stdout);
        }
        if (c == last) { same++; continue; }
        if (!first) first = c;
        if (c > last + 1 && frames > 0) missed += (long)(c - last - 1);
        last = c;
        frames++;
        double s = 0;
        for (uint64_t k = 0; k < n; k++) {
            double v = buf[k];
            if (!isfinite(v) || fabs(v) > stroke) bad++;
            else if (fabs(v) > max_abs) max_abs = fabs(v);
            s += v;
        }
        mean = s / (double)n;
    }
    printf("{\"wakes\": %ld, \"frames\": %ld, \"same\": %ld, \"missed\": %ld, \"bad\": %ld, "
           "\"torn_retries\": %ld, \"max_abs\": %.9g, \"mean\": %.9g, \"first_cnt0\": %lu, "
           "\"last_cnt0\": %lu, \"sem\": %d, \"lat_mean_ns\": %ld, \"lat_max_ns\": %ld}\n",
           wakes, frames, same, missed, bad, torn_retries, max_abs, mean, (unsigned long)first,
           (unsigned long)last, sem, (long)(wakes ? lat_sum / wakes : 0), (long)lat_max);
    im.semReadPID[sem] = 0;
    ImageStreamIO_closeIm(&im);
    return wakes ? 0 : 2;
}

static int info(int argc, char **argv) {
    if (argc < 3) return 1;
    IMAGE im;
    memset(&im, 0, sizeof im);
    if (ImageStreamIO_openIm(&im, argv[2]) != IMAGESTREAMIO_SUCCESS) {
        fprintf(stderr, "isio_peer: ImageStreamIO_openIm(%s) failed\n", argv[2]);
        return 1;
    }
    IMAGE_METADATA *md = im.md;
    int waited = -1, sem = -1;
    uint64_t cnt_before = md->cnt0;
    if (argc > 3) {
        sem = ImageStreamIO_getsemwaitindex(&im, 0);
        ImageStreamIO_semflush(&im, sem);
        cnt_before = md->cnt0;
        printf("{\"event\": \"ready\", \"sem\": %d}\n", sem);
        fflush(stdout);
        struct timespec dl = deadline_in(atof(argv[3]));
        waited = ImageStreamIO_semtimedwait(&im, sem, &dl) == 0;
    }
    int inode_ok = ImageStreamIO_check_image_inode(&im) == IMAGESTREAMIO_SUCCESS;
    printf("{\"version\": \"%s\", \"name\": \"%s\", \"naxis\": %d, \"size\": [%u, %u, %u], "
           "\"datatype\": %d, \"nelement\": %lu, \"cnt0\": %lu, \"cnt1\": %lu, \"write\": %d, \"sem\": %d, "
           "\"NBkw\": %d, \"creatorPID\": %d, \"memsize\": %lu, \"inode_ok\": %d, \"imagetype\": %lu, "
           "\"writetime_ns\": %ld, \"atime_ns\": %ld, \"now_ns\": %ld, \"trace_cnt0\": %lu, "
           "\"trace_pid\": %d, \"semwait\": %d, \"semindex\": %d, \"cnt0_before\": %lu, \"first\": [",
           md->version, md->name, md->naxis, md->size[0], md->size[1], md->size[2], md->datatype,
           (unsigned long)md->nelement, (unsigned long)md->cnt0, (unsigned long)md->cnt1, md->write, md->sem,
           md->NBkw, md->creatorPID, (unsigned long)im.memsize, inode_ok, (unsigned long)md->imagetype,
           (long)ns_of(md->writetime), (long)ns_of(md->atime), (long)now_ns(CLOCK_ISIO),
           (unsigned long)im.streamproctrace[0].cnt0, im.streamproctrace[0].procwrite_PID, waited, sem,
           (unsigned long)cnt_before);
    for (uint64_t k = 0; k < md->nelement && k < 4; k++) {
        double v = md->datatype == _DATATYPE_FLOAT ? im.array.F[k]
                 : md->datatype == _DATATYPE_UINT16 ? im.array.UI16[k]
                 : md->datatype == _DATATYPE_INT32 ? im.array.SI32[k] : NAN;
        if (isnan(v)) printf("%snull", k ? ", " : ""); else printf("%s%.9g", k ? ", " : "", v);
    }
    printf("], \"semvals\": [");
    for (int i = 0; i < md->sem; i++) printf("%s%ld", i ? ", " : "", ImageStreamIO_semvalue(&im, i));
    printf("]}\n");
    if (sem >= 0) im.semReadPID[sem] = 0;
    ImageStreamIO_closeIm(&im);
    return 0;
}

static int write_value(int argc, char **argv) {
    if (argc < 4) return 1;
    IMAGE im;
    memset(&im, 0, sizeof im);
    if (ImageStreamIO_openIm(&im, argv[2]) != IMAGESTREAMIO_SUCCESS || im.md->datatype != _DATATYPE_FLOAT) {
        fprintf(stderr, "isio_peer: cannot open %s as float32\n", argv[2]);
        return 1;
    }
    float v = (float)atof(argv[3]);
    im.md->write = 1;
    BARRIER();
    for (uint64_t k = 0; k < im.md->nelement; k++) im.array.F[k] = v;
    BARRIER();
    ImageStreamIO_UpdateIm(&im);
    printf("{\"cnt0\": %lu}\n", (unsigned long)im.md->cnt0);
    ImageStreamIO_closeIm(&im);
    return 0;
}

int main(int argc, char **argv) {
    if (argc < 2) goto usage;
    if (!strcmp(argv[1], "camera")) return camera(argc, argv);
    if (!strcmp(argv[1], "dm")) return dm(argc, argv);
    if (!strcmp(argv[1], "info")) return info(argc, argv);
    if (!strcmp(argv[1], "write")) return write_value(argc, argv);
usage:
    fprintf(stderr, "usage: isio_peer camera|dm|info|write ... (see the source's head)\n");
    return 1;
}
