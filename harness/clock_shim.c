/* A wall clock that can be stepped, for one process: LD_PRELOAD this, and clock_gettime() on
 * CLOCK_REALTIME (and its coarse variant) returns the real time plus the offset, in nanoseconds,
 * written in the file named by SAI_CLOCK_OFFSET_FILE (re-read every 20 ms of monotonic time; no
 * file or no number: 0). The monotonic clocks are left alone, as an NTP step leaves them.
 * libfaketime does the same but, with the monotonic clock left real, breaks Python's
 * time.sleep (EINVAL from clock_nanosleep). Built by harness/clock_step.py. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

typedef int (*clock_gettime_fn)(clockid_t, struct timespec *);

static clock_gettime_fn real_clock_gettime;
static volatile long long offset_ns;
static volatile long long next_read_ns;

static long long read_offset(void) {
    const char *path = getenv("SAI_CLOCK_OFFSET_FILE");
    long long value = 0;
    if (path == NULL) return 0;
    FILE *file = fopen(path, "r");
    if (file == NULL) return 0;
    if (fscanf(file, "%lld", &value) != 1) value = 0;
    fclose(file);
    return value;
}

int clock_gettime(clockid_t clock, struct timespec *ts) {
    if (real_clock_gettime == NULL) real_clock_gettime = (clock_gettime_fn)dlsym(RTLD_NEXT, "clock_gettime");
    int rc = real_clock_gettime(clock, ts);
    if (rc != 0 || (clock != CLOCK_REALTIME && clock != CLOCK_REALTIME_COARSE)) return rc;
    struct timespec mono;
    real_clock_gettime(CLOCK_MONOTONIC, &mono);
    long long mono_ns = (long long)mono.tv_sec * 1000000000LL + mono.tv_nsec;
    if (mono_ns >= next_read_ns) {
        offset_ns = read_offset();
        next_read_ns = mono_ns + 20000000LL;
    }
    long long total = (long long)ts->tv_sec * 1000000000LL + ts->tv_nsec + offset_ns;
    ts->tv_sec = (time_t)(total / 1000000000LL);
    ts->tv_nsec = (long)(total % 1000000000LL);
    return rc;
}
