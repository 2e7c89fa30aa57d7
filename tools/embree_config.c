/* Preloaded (LD_PRELOAD) into a Python that runs Mitsuba's LLVM variant: adds
 * $TRAVLAB_EMBREE_CONFIG (for example "max_isa=avx2") to the configuration Mitsuba gives
 * rtcNewDevice, which it calls itself with only its thread counts. tools/isa_bench.py builds it.
 * travlab_embree_config() returns what was added, once Embree's device exists. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>

typedef void *(*new_device_fn)(const char *);
static char added[1024];

const char *travlab_embree_config(void) { return added[0] ? added : NULL; }

void *_ZN7mitsuba12rtcNewDeviceEPKc(const char *config) {
    void *lib = dlopen("libembree3.so", RTLD_NOLOAD | RTLD_LAZY);
    new_device_fn real = (new_device_fn) dlsym(lib ? lib : RTLD_NEXT, "_ZN7mitsuba12rtcNewDeviceEPKc");
    const char *extra = getenv("TRAVLAB_EMBREE_CONFIG");
    static char merged[2048];
    if (!real) {
        fprintf(stderr, "embree_config: Mitsuba's rtcNewDevice not found\n");
        abort();
    }
    if (!extra || !*extra)
        return real(config);
    snprintf(merged, sizeof merged, "%s%s%s", config ? config : "", config && *config ? "," : "", extra);
    snprintf(added, sizeof added, "%s", extra);
    return real(merged);
}
