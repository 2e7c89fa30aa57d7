/* Sampling profiler for the JIT code of a running process, loaded with ctypes by
 * tools/jit_profile.py: every thread of the process gets a CPU-time timer that raises
 * SIGPROF every `period_us` of that thread's CPU time, and the handler records the
 * interrupted instruction pointer. Needs no perf and no perf_event_open (which container
 * seccomp profiles often refuse), only POSIX timers.
 *
 *   int  ips_start(long period_us)   arm a timer on every thread now in /proc/self/task
 *   int  ips_stop(void)              disarm them; returns the number of samples
 *   long ips_copy(unsigned long *out, long n)   copy up to n recorded addresses
 */
#define _GNU_SOURCE
#include <dirent.h>
#include <signal.h>
#include <stdlib.h>
#include <string.h>
#include <sys/syscall.h>
#include <time.h>
#include <ucontext.h>
#include <unistd.h>

#define MAX_SAMPLES (1L << 22)
#define MAX_THREADS 1024

static unsigned long samples[MAX_SAMPLES];
static volatile long n_samples = 0;
static timer_t timers[MAX_THREADS];
static int n_timers = 0;

static void on_sigprof(int sig, siginfo_t *info, void *ctx) {
    (void) sig; (void) info;
    long i = __atomic_fetch_add(&n_samples, 1, __ATOMIC_RELAXED);
    if (i < MAX_SAMPLES)
        samples[i] = (unsigned long) ((ucontext_t *) ctx)->uc_mcontext.gregs[REG_RIP];
}

/* The CPU-time clock of thread `tid` (the kernel's encoding, as pthread_getcpuclockid's). */
static clockid_t thread_clock(pid_t tid) { return (clockid_t) ((~(unsigned) tid << 3) | 6); }

int ips_start(long period_us) {
    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_sigaction = on_sigprof;
    sa.sa_flags = SA_SIGINFO | SA_RESTART;
    sigemptyset(&sa.sa_mask);
    if (sigaction(SIGPROF, &sa, NULL) != 0)
        return -1;
    n_samples = 0;
    DIR *d = opendir("/proc/self/task");
    if (!d)
        return -1;
    struct dirent *e;
    while ((e = readdir(d)) && n_timers < MAX_THREADS) {
        pid_t tid = (pid_t) atoi(e->d_name);
        if (tid <= 0)
            continue;
        struct sigevent sev;
        memset(&sev, 0, sizeof sev);
        sev.sigev_notify = SIGEV_THREAD_ID;
        sev.sigev_signo = SIGPROF;
        sev._sigev_un._tid = tid;
        timer_t t;
        if (timer_create(thread_clock(tid), &sev, &t) != 0)
            continue;
        struct itimerspec its;
        its.it_interval.tv_sec = period_us / 1000000;
        its.it_interval.tv_nsec = (period_us % 1000000) * 1000;
        its.it_value = its.it_interval;
        if (timer_settime(t, 0, &its, NULL) == 0)
            timers[n_timers++] = t;
        else
            timer_delete(t);
    }
    closedir(d);
    return n_timers;
}

int ips_stop(void) {
    for (int i = 0; i < n_timers; ++i)
        timer_delete(timers[i]);
    n_timers = 0;
    long n = n_samples;
    return (int) (n < MAX_SAMPLES ? n : MAX_SAMPLES);
}

long ips_copy(unsigned long *out, long n) {
    long m = n_samples < MAX_SAMPLES ? n_samples : MAX_SAMPLES;
    if (n < m)
        m = n;
    memcpy(out, samples, (size_t) m * sizeof(unsigned long));
    return m;
}
