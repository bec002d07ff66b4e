/*
 * An agent's flight loop in C: load an rfswarm agent package, then run control cycles and
 * observer scans read from an input file, printing the results (full precision) so that they can
 * be compared with the Rust / Python implementation (tests/test_flight.py does).
 *
 * Build (after `cargo build -p rfswarm-ffi`):
 *   gcc -std=c99 -O2 -Wall -Wextra -I rust/rfswarm-ffi/include examples/c/agent_cycle.c \
 *       target/debug/librfswarm_ffi.a -lm -lpthread -ldl -o agent_cycle
 * Run:
 *   ./agent_cycle agent.pkg cycles.txt
 *
 * Input file (whitespace separated):
 *   CYCLES n        then n lines: step own[6] states[n_in*6] available[n_in]
 *   INIT n          then n lines: w m[6] P[36]   (the observer's initial intensity, dx = 6)
 *   SCANS s         then s lines: predict m dz z[m*dz]
 * Output: "u step u0 u1 u2" per cycle, "scan k components cardinality n_extracted" per scan.
 * All memory is the caller's: buffers are sized once, before the loop.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "rfswarm.h"

#define MAX_MEAS 4096

static unsigned char *read_file(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    long n = ftell(f);
    fseek(f, 0, SEEK_SET);
    unsigned char *buf = malloc(n > 0 ? (size_t)n : 1);
    if (buf && fread(buf, 1, (size_t)n, f) != (size_t)n) {
        free(buf);
        buf = NULL;
    }
    fclose(f);
    *len = (size_t)n;
    return buf;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s agent.pkg input.txt\n", argv[0]);
        return 2;
    }
    size_t len = 0;
    unsigned char *pkg = read_file(argv[1], &len);
    if (!pkg) {
        fprintf(stderr, "cannot read %s\n", argv[1]);
        return 2;
    }
    RfswarmAgent *agent = NULL;
    RfswarmStatus st = rfswarm_agent_new(pkg, len, &agent);
    free(pkg);
    if (st != RfswarmStatus_Ok) {
        fprintf(stderr, "rfswarm_agent_new: status %d\n", (int)st);
        return 1;
    }
    size_t n_in = rfswarm_agent_n_neighbours(agent);
    printf("rfswarm %s slot %lld neighbours %zu horizon %zu\n", rfswarm_version(),
           (long long)rfswarm_agent_slot(agent), n_in, rfswarm_agent_horizon(agent));

    /* caller-owned buffers, sized once */
    double own[6], u[3];
    double *states = calloc(n_in * 6, sizeof(double));
    unsigned char *avail = calloc(n_in, 1);
    double *z = calloc(MAX_MEAS * 6, sizeof(double));
    double *est = calloc(1024 * 6, sizeof(double));
    if (!states || !avail || !z || !est) return 2;

    FILE *in = fopen(argv[2], "r");
    if (!in) {
        fprintf(stderr, "cannot read %s\n", argv[2]);
        return 2;
    }
    char word[16];
    int rc = 0;
    while (fscanf(in, "%15s", word) == 1) {
        if (strcmp(word, "CYCLES") == 0) {
            long n = 0;
            if (fscanf(in, "%ld", &n) != 1) { rc = 2; break; }
            for (long c = 0; c < n; c++) {
                size_t step = 0;
                if (fscanf(in, "%zu", &step) != 1) { rc = 2; break; }
                for (int i = 0; i < 6; i++) if (fscanf(in, "%lf", &own[i]) != 1) rc = 2;
                for (size_t i = 0; i < n_in * 6; i++) if (fscanf(in, "%lf", &states[i]) != 1) rc = 2;
                for (size_t i = 0; i < n_in; i++) {
                    int a = 0;
                    if (fscanf(in, "%d", &a) != 1) rc = 2;
                    avail[i] = (unsigned char)(a != 0);
                }
                if (rc) break;
                st = rfswarm_agent_control(agent, step, own, states, avail, u);
                if (st != RfswarmStatus_Ok) {
                    printf("error %zu %d\n", step, (int)st);
                    continue;
                }
                printf("u %zu %.17g %.17g %.17g\n", step, u[0], u[1], u[2]);
            }
        } else if (strcmp(word, "INIT") == 0) {
            size_t n = 0;
            if (fscanf(in, "%zu", &n) != 1 || n > 1024) { rc = 2; break; }
            double *w = calloc(n + 1, sizeof(double));
            double *m = calloc((n + 1) * 6, sizeof(double));
            double *p = calloc((n + 1) * 36, sizeof(double));
            if (!w || !m || !p) return 2;
            for (size_t i = 0; i < n && !rc; i++) {
                if (fscanf(in, "%lf", &w[i]) != 1) rc = 2;
                for (int c = 0; c < 6; c++) if (fscanf(in, "%lf", &m[i * 6 + c]) != 1) rc = 2;
                for (int c = 0; c < 36; c++) if (fscanf(in, "%lf", &p[i * 36 + c]) != 1) rc = 2;
            }
            if (!rc) {
                st = rfswarm_observer_set_intensity(agent, n, w, m, p);
                printf("init %zu %d\n", n, (int)st);
            }
            free(w);
            free(m);
            free(p);
        } else if (strcmp(word, "SCANS") == 0) {
            long n = 0;
            if (fscanf(in, "%ld", &n) != 1) { rc = 2; break; }
            for (long k = 0; k < n; k++) {
                int predict = 1;
                size_t m = 0, dz = 0;
                if (fscanf(in, "%d %zu %zu", &predict, &m, &dz) != 3 || m > MAX_MEAS || dz > 6) { rc = 2; break; }
                for (size_t i = 0; i < m * dz; i++) if (fscanf(in, "%lf", &z[i]) != 1) rc = 2;
                if (rc) break;
                RfswarmScanReport rep;
                st = rfswarm_observer_step(agent, z, m, predict, &rep);
                if (st != RfswarmStatus_Ok) {
                    printf("error scan %ld %d\n", k, (int)st);
                    continue;
                }
                size_t ne = 0;
                st = rfswarm_observer_extract(agent, est, 1024, &ne);
                printf("scan %ld %zu %.17g %zu\n", k, rep.components, rfswarm_observer_cardinality(agent), ne);
            }
        } else {
            fprintf(stderr, "unknown section %s\n", word);
            rc = 2;
            break;
        }
        if (rc) break;
    }
    fclose(in);
    free(states);
    free(avail);
    free(z);
    free(est);
    rfswarm_agent_free(agent);
    return rc;
}
