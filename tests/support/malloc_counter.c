/* An LD_PRELOAD counter of the C allocator, for tests/opencv_alloc.rs.
 *
 * Rust's counting global allocator (tests/no_alloc.rs) cannot see OpenCV's
 * C++ allocations. Preloaded before libc, these definitions of malloc & co.
 * take every call of the process: cv::fastMalloc (posix_memalign),
 * libstdc++'s operator new (_Znwm calls malloc@plt; the aligned one calls
 * aligned_alloc@plt), and Rust's System allocator (malloc / posix_memalign /
 * realloc) too, which the measured process subtracts with its own counter.
 *
 * They forward to glibc's __libc_* entry points, not to dlsym(RTLD_NEXT):
 * dlsym itself allocates, which would recurse before the first count.
 *
 * The measured process finds tiltcam_malloc_counts with
 * dlsym(RTLD_DEFAULT, ...); when it is absent the library was not preloaded.
 * Counting is process-wide (relaxed atomics), so OpenCV's worker threads
 * are counted too.
 *
 * Build: cc -shared -fPIC -O2 -o libtiltcam_malloc_counter.so malloc_counter.c
 */
#define _GNU_SOURCE
#include <errno.h>
#include <execinfo.h>
#include <stdatomic.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <unistd.h>

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void __libc_free(void *);
extern void *__libc_memalign(size_t, size_t);

/* Allocation sizes by power of two: bucket b holds sizes in [2^(b-1), 2^b). */
#define TILTCAM_SIZE_BUCKETS 40

/* Layout shared with tests/opencv_alloc.rs (#[repr(C)] there). */
struct tiltcam_malloc_counts {
    uint64_t allocs;   /* malloc, calloc, memalign family, realloc(NULL, n) */
    uint64_t reallocs; /* realloc of a live block */
    uint64_t frees;    /* free / realloc(p, 0) of a non-NULL block */
    uint64_t bytes;    /* bytes asked for by allocs and reallocs (new size) */
    uint64_t largest;  /* largest single request */
    uint64_t by_size[TILTCAM_SIZE_BUCKETS];
};

static _Atomic uint64_t n_allocs, n_reallocs, n_frees, n_bytes, n_largest;
static _Atomic uint64_t n_by_size[TILTCAM_SIZE_BUCKETS];

/* Optional tracing of call sites: the next `trace_left` allocations write a
 * backtrace to `trace_fd`. backtrace() allocates on its first call (it loads
 * libgcc_s), so the hook is re-entrancy guarded and the trace primed outside
 * any allocation. */
static _Atomic int trace_left;
static int trace_fd = -1;
static __thread int in_hook;

static void count(size_t n, int realloc_of_live) {
    if (realloc_of_live)
        atomic_fetch_add_explicit(&n_reallocs, 1, memory_order_relaxed);
    else
        atomic_fetch_add_explicit(&n_allocs, 1, memory_order_relaxed);
    atomic_fetch_add_explicit(&n_bytes, n, memory_order_relaxed);
    uint64_t big = atomic_load_explicit(&n_largest, memory_order_relaxed);
    while (n > big && !atomic_compare_exchange_weak_explicit(&n_largest, &big, n, memory_order_relaxed, memory_order_relaxed)) {
    }
    int b = 0;
    while (b < TILTCAM_SIZE_BUCKETS - 1 && (n >> b) != 0)
        b++;
    atomic_fetch_add_explicit(&n_by_size[b], 1, memory_order_relaxed);
    if (atomic_load_explicit(&trace_left, memory_order_relaxed) > 0 && !in_hook) {
        in_hook = 1;
        if (atomic_fetch_sub_explicit(&trace_left, 1, memory_order_relaxed) > 0) {
            void *frames[24];
            int k = backtrace(frames, 24);
            char line[64];
            int len = snprintf(line, sizeof line, "== alloc %zu bytes\n", n);
            if (write(trace_fd, line, (size_t)len) < 0) {
            }
            backtrace_symbols_fd(frames, k, trace_fd);
        }
        in_hook = 0;
    }
}

void *malloc(size_t n) {
    void *p = __libc_malloc(n);
    if (p)
        count(n, 0);
    return p;
}

void *calloc(size_t k, size_t n) {
    void *p = __libc_calloc(k, n);
    if (p)
        count(k * n, 0);
    return p;
}

void *realloc(void *old, size_t n) {
    if (old && n == 0) {
        atomic_fetch_add_explicit(&n_frees, 1, memory_order_relaxed);
        __libc_free(old);
        return NULL;
    }
    void *p = __libc_realloc(old, n);
    if (p)
        count(n, old != NULL);
    return p;
}

void free(void *p) {
    if (p)
        atomic_fetch_add_explicit(&n_frees, 1, memory_order_relaxed);
    __libc_free(p);
}

void *memalign(size_t align, size_t n) {
    void *p = __libc_memalign(align, n);
    if (p)
        count(n, 0);
    return p;
}

void *aligned_alloc(size_t align, size_t n) {
    return memalign(align, n);
}

int posix_memalign(void **out, size_t align, size_t n) {
    if (align < sizeof(void *) || (align & (align - 1)) != 0)
        return EINVAL;
    void *p = __libc_memalign(align, n);
    if (!p)
        return ENOMEM;
    count(n, 0);
    *out = p;
    return 0;
}

void *valloc(size_t n) {
    return memalign((size_t)sysconf(_SC_PAGESIZE), n);
}

void *pvalloc(size_t n) {
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    return memalign(page, (n + page - 1) & ~(page - 1));
}

/* ---- what the measured process calls ---- */

void tiltcam_malloc_counts(struct tiltcam_malloc_counts *out) {
    out->allocs = atomic_load_explicit(&n_allocs, memory_order_relaxed);
    out->reallocs = atomic_load_explicit(&n_reallocs, memory_order_relaxed);
    out->frees = atomic_load_explicit(&n_frees, memory_order_relaxed);
    out->bytes = atomic_load_explicit(&n_bytes, memory_order_relaxed);
    out->largest = atomic_load_explicit(&n_largest, memory_order_relaxed);
    for (int b = 0; b < TILTCAM_SIZE_BUCKETS; b++)
        out->by_size[b] = atomic_load_explicit(&n_by_size[b], memory_order_relaxed);
}

/* Resets only the running maximum (the counts are read as differences). */
void tiltcam_malloc_reset_largest(void) {
    atomic_store_explicit(&n_largest, 0, memory_order_relaxed);
}

/* Trace the next `max_events` allocations (any thread) to `fd`; 0 stops. */
void tiltcam_malloc_trace(int fd, int max_events) {
    in_hook = 1;
    void *prime[2];
    backtrace(prime, 2);
    in_hook = 0;
    trace_fd = fd;
    atomic_store_explicit(&trace_left, max_events, memory_order_relaxed);
}
