/* An independent reader of plwfs-rtc streams, written from docs/streams.md alone.
 *
 *   c_reader NAME            print the header and the latest frame as one JSON object
 *   c_reader NAME --wait S   register a reader semaphore, wait up to S seconds for the next
 *                            frame, print it, unregister
 *   c_reader NAME --history K  print the header and the last K frames kept in the history
 *                            ring (docs/streams.md "History ring"), oldest first, with stamps
 *
 * Reads format version 3 (versions 1 and 2, and any other, are refused).
 * Build: cc -O2 -o c_reader c_reader.c -pthread
 * Exit status: 0 ok, 1 usage or format error, 2 timeout, 3 writer dead.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <sched.h>
#include <semaphore.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#define HEADER_BYTES 4096
#define SLOT_OFF 256
#define SLOT_BYTES 64
#define FLAG_OBSOLETE 1u
#define OFF_TAG 2328
#define OFF_WRITER_STATE 2336
#define OFF_STAMP_BACKSTEPS 2344
#define HIST_STAMP_BYTES 40

#define BARRIER() __asm__ __volatile__("" ::: "memory")

static unsigned char *base;
static size_t map_len;

static volatile uint64_t *u64at(size_t off) { return (volatile uint64_t *)(base + off); }
static uint32_t u32at(size_t off) { uint32_t v; memcpy(&v, base + off, 4); return v; }

static int die(const char *msg) { fprintf(stderr, "c_reader: %s\n", msg); return 1; }

/* seqlock read of the payload and the dynamic fields, docs/streams.md "Reading a frame" */
static void read_frame(unsigned char *out, uint64_t nbytes, uint64_t stamp[5]) {
    for (;;) {
        uint64_t s1 = *u64at(192);
        if (s1 & 1) { sched_yield(); continue; }
        BARRIER();
        memcpy(out, base + HEADER_BYTES, nbytes);
        stamp[0] = *u64at(200); stamp[1] = *u64at(208);
        stamp[2] = *u64at(216); stamp[3] = *u64at(224);
        stamp[4] = *u64at(OFF_TAG);
        BARRIER();
        if (*u64at(192) == s1) return;
    }
}

/* one history entry, docs/streams.md "Reading the history": 1 if it held frame `cnt` untorn */
static int read_entry(size_t entry_off, uint64_t cnt, unsigned char *out, uint64_t nbytes,
                      uint64_t stamp[5]) {
    if (*u64at(entry_off) != cnt) return 0;
    BARRIER();
    memcpy(out, base + entry_off + HIST_STAMP_BYTES, nbytes);
    for (int i = 1; i < 5; i++) stamp[i] = *u64at(entry_off + 8 * i);
    BARRIER();
    stamp[0] = *u64at(entry_off);
    return stamp[0] == cnt;
}

static void print_elem(const char *dt, const unsigned char *p) {
    if (!strcmp(dt, "<f4")) { float v; memcpy(&v, p, 4); printf("%.9g", v); }
    else if (!strcmp(dt, "<f8")) { double v; memcpy(&v, p, 8); printf("%.17g", v); }
    else if (!strcmp(dt, "<i4")) { int32_t v; memcpy(&v, p, 4); printf("%d", v); }
    else if (!strcmp(dt, "<i8")) { int64_t v; memcpy(&v, p, 8); printf("%lld", (long long)v); }
    else if (!strcmp(dt, "<u2")) { uint16_t v; memcpy(&v, p, 2); printf("%u", v); }
    else if (!strcmp(dt, "<u8")) { uint64_t v; memcpy(&v, p, 8); printf("%llu", (unsigned long long)v); }
    else if (!strcmp(dt, "|u1")) { printf("%u", *p); }
    else printf("null");
}

static int writer_alive(void) {
    uint64_t pid = *u64at(232), start = *u64at(240);
    char path[64], buf[1024];
    snprintf(path, sizeof path, "/proc/%llu/stat", (unsigned long long)pid);
    FILE *f = fopen(path, "r");
    if (!f) return 0;
    size_t n = fread(buf, 1, sizeof buf - 1, f);
    fclose(f);
    buf[n] = 0;
    char *p = strrchr(buf, ')');
    if (!p) return 0;
    p += 2;                                   /* field 3: state */
    if (*p == 'Z' || *p == 'X') return 0;
    if (start == 0) return 1;
    for (int field = 3; field < 22 && p; field++) { p = strchr(p, ' '); if (p) p++; }
    return p && strtoull(p, NULL, 10) == start;
}

/* docs/streams.md "Registering a reader"; returns the slot or -1 */
static int register_slot(int fd, const char *sem_name, uint64_t last_cnt) {
    int slot = -1;
    flock(fd, LOCK_EX);
    for (int i = 0; i < 32; i++) {
        size_t s = SLOT_OFF + (size_t)i * SLOT_BYTES;
        if (*u64at(s) & 1) continue;
        memset(base + s + 24, 0, 40);
        memcpy(base + s + 24, sem_name, strnlen(sem_name, 39));
        *u64at(s + 8) = (uint64_t)getpid();
        *u64at(s + 16) = last_cnt;
        BARRIER();
        *u64at(s) += 1;
        *u64at(248) += 1;
        slot = i;
        break;
    }
    flock(fd, LOCK_UN);
    return slot;
}

static void release_slot(int fd, int slot) {
    size_t s = SLOT_OFF + (size_t)slot * SLOT_BYTES;
    flock(fd, LOCK_EX);
    if (*u64at(s) & 1) { *u64at(s) += 1; *u64at(s + 8) = 0; *u64at(248) += 1; }
    flock(fd, LOCK_UN);
}

int main(int argc, char **argv) {
    if (argc != 2 && !(argc == 4 && (!strcmp(argv[2], "--wait") || !strcmp(argv[2], "--history"))))
        return die("usage: c_reader NAME [--wait SECONDS | --history K]");
    char path[256];
    snprintf(path, sizeof path, "/dev/shm/%s.stream", argv[1]);
    int fd = open(path, O_RDWR);
    if (fd < 0) return die("cannot open the segment");
    struct stat st;
    fstat(fd, &st);
    if (st.st_size < HEADER_BYTES) return die("file shorter than a header");
    map_len = (size_t)st.st_size;
    base = mmap(NULL, map_len, PROT_READ | PROT_WRITE, MAP_SHARED, fd, 0);
    if (base == MAP_FAILED) return die("mmap failed");

    if (memcmp(base, "PLWFSSTM", 8)) return die("bad magic");
    if (u32at(8) != 3) return die("unknown format version (this reader knows version 3)");
    if (u32at(12) != HEADER_BYTES) return die("header_bytes is not 4096");
    char name[65] = {0}, dtype[9] = {0};
    memcpy(name, base + 16, 64);
    memcpy(dtype, base + 80, 8);
    uint32_t ndim = u32at(88), itemsize = u32at(92);
    uint64_t shape[8], count = 1;
    if (ndim > 8) return die("ndim > 8");
    for (uint32_t i = 0; i < ndim; i++) { shape[i] = *u64at(96 + 8 * i); count *= shape[i]; }
    uint64_t data_bytes = *u64at(160);
    if (data_bytes != count * itemsize || (uint64_t)st.st_size < HEADER_BYTES + data_bytes)
        return die("inconsistent sizes");
    uint64_t depth = *u64at(2304), ring_off = *u64at(2312), entry_bytes = *u64at(2320);
    if (depth && (ring_off < HEADER_BYTES + data_bytes || ring_off % 64 || entry_bytes < HIST_STAMP_BYTES + data_bytes
                  || entry_bytes % 64 || (uint64_t)st.st_size < ring_off + depth * entry_bytes))
        return die("inconsistent history ring");

    int rc = 0;
    if (argc == 4 && !strcmp(argv[2], "--history")) {
        uint64_t want = strtoull(argv[3], NULL, 10), n = *u64at(200);
        uint64_t kept = n < depth ? n : depth;
        if (want > kept) want = kept;
        unsigned char *frame = malloc(data_bytes ? data_bytes : 1);
        printf("{\"name\": \"%s\", \"history\": %llu, \"frames_written\": %llu, \"frames\": [",
               name, (unsigned long long)depth, (unsigned long long)n);
        int first = 1;
        for (uint64_t c = n - want + 1; c <= n; c++) {
            uint64_t stamp[5];
            if (!read_entry(ring_off + ((c - 1) % depth) * entry_bytes, c, frame, data_bytes, stamp))
                continue;                       /* overwritten meanwhile: lost */
            printf("%s{\"cnt\": %llu, \"write_time_ns\": %llu, \"source_cnt\": %llu, "
                   "\"source_time_ns\": %llu, \"tag\": %llu, \"data\": [", first ? "" : ", ",
                   (unsigned long long)stamp[0], (unsigned long long)stamp[1],
                   (unsigned long long)stamp[2], (unsigned long long)stamp[3],
                   (unsigned long long)stamp[4]);
            for (uint64_t i = 0; i < count; i++) {
                if (i) printf(", ");
                print_elem(dtype, frame + i * itemsize);
            }
            printf("]}");
            first = 0;
        }
        printf("]}\n");
        free(frame);
        munmap(base, map_len);
        close(fd);
        return 0;
    }
    if (argc == 4) {
        double timeout = atof(argv[3]);
        char sem_name[40];
        snprintf(sem_name, sizeof sem_name, "/plwfs.r.%d.0", (int)getpid());
        sem_t *sem = sem_open(sem_name, O_CREAT | O_EXCL, 0600, 0);  /* docs: 0600, or 0660 for a group */
        if (sem == SEM_FAILED) return die("sem_open failed");
        uint64_t seen = *u64at(200);
        int slot = register_slot(fd, sem_name, seen);
        if (slot < 0) { sem_unlink(sem_name); return die("no free slot"); }
        printf("{\"event\": \"registered\", \"slot\": %d, \"sem\": \"%s\"}\n", slot, sem_name);
        fflush(stdout);
        struct timespec now;
        clock_gettime(CLOCK_MONOTONIC, &now);
        double deadline = now.tv_sec + now.tv_nsec * 1e-9 + timeout;
        rc = 2;
        for (;;) {                              /* wait in 0.15 s slices */
            struct timespec ts;
            clock_gettime(CLOCK_REALTIME, &ts); /* sem_timedwait takes CLOCK_REALTIME */
            ts.tv_nsec += 150000000L;
            if (ts.tv_nsec >= 1000000000L) { ts.tv_sec++; ts.tv_nsec -= 1000000000L; }
            int got = sem_timedwait(sem, &ts) == 0;
            if (*u64at(200) > seen) { rc = 0; break; }
            if (!got) {
                if (!writer_alive()) { rc = 3; break; }
                if (*u64at(176) & FLAG_OBSOLETE) { rc = 1; break; }
                clock_gettime(CLOCK_MONOTONIC, &now);
                if (now.tv_sec + now.tv_nsec * 1e-9 > deadline) break;
            }
        }
        release_slot(fd, slot);
        sem_unlink(sem_name);
        sem_close(sem);
        if (rc) { fprintf(stderr, "c_reader: wait ended with status %d\n", rc); return rc; }
    }

    unsigned char *frame = malloc(data_bytes ? data_bytes : 1);
    uint64_t stamp[5];
    read_frame(frame, data_bytes, stamp);
    /* writer_state 2: closed cleanly; otherwise writer_pid is alive or died without closing */
    const char *state = *u64at(OFF_WRITER_STATE) == 2 ? "closed" : writer_alive() ? "alive" : "dead";
    printf("{\"name\": \"%s\", \"dtype\": \"%s\", \"shape\": [", name, dtype);
    for (uint32_t i = 0; i < ndim; i++) printf("%s%llu", i ? ", " : "", (unsigned long long)shape[i]);
    printf("], \"frames_written\": %llu, \"write_time_ns\": %llu, \"source_cnt\": %llu, "
           "\"source_time_ns\": %llu, \"tag\": %llu, \"writer_pid\": %llu, \"writer_alive\": %s, "
           "\"writer_state\": \"%s\", \"stamp_backsteps\": %llu, \"history\": %llu, \"data\": [",
           (unsigned long long)stamp[0], (unsigned long long)stamp[1], (unsigned long long)stamp[2],
           (unsigned long long)stamp[3], (unsigned long long)stamp[4], (unsigned long long)*u64at(232),
           writer_alive() ? "true" : "false", state, (unsigned long long)*u64at(OFF_STAMP_BACKSTEPS),
           (unsigned long long)depth);
    for (uint64_t i = 0; i < count; i++) {
        if (i) printf(", ");
        print_elem(dtype, frame + i * itemsize);
    }
    printf("]}\n");
    free(frame);
    munmap(base, map_len);
    close(fd);
    return 0;
}
