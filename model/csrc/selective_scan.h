/* The native selective scan's entry points (selective_scan.c) and its layout constants, for
 * selective_scan.c itself and for what links it in (../../export/csrc/ort_selective_scan.c).
 * Layouts and meaning: the comments at each definition in selective_scan.c. */
#ifndef DRIVEMAMBA_SELECTIVE_SCAN_H
#define DRIVEMAMBA_SELECTIVE_SCAN_H

#include <stdint.h>

#define VW 8          /* floats per vector; N must be a multiple of it */
#define MAX_STATE 256 /* largest N */

int drivemamba_scan_fwd(const float *u, const float *delta, const float *A, const float *B, const float *C,
                        const float *D, const float *z, const float *bias, int softplus, float *out,
                        float *ypre, int64_t batch, int64_t d, int64_t L, int64_t N, int n_threads);

int drivemamba_scan_fwd_strided(const float *u, const int64_t *su, const float *delta, const int64_t *sdelta,
                                const float *A, const float *B, const float *C, const float *D, const float *z,
                                const int64_t *sz, const float *bias, int softplus, int reverse, float *out,
                                const int64_t *sout, int64_t batch, int64_t d, int64_t L, int64_t N,
                                int n_threads);

int drivemamba_scan_bwd(const float *u, const float *delta, const float *A, const float *B, const float *C,
                        const float *D, const float *z, const float *bias, int softplus, const float *ypre,
                        const float *g_out, float *du, float *ddelta, float *dA, float *dB_parts,
                        float *dC_parts, float *dD, float *dz, float *dbias, int64_t batch, int64_t d,
                        int64_t L, int64_t N, int n_threads);

int drivemamba_state_to_steps(const float *x, float *out, int64_t batch, int64_t N, int64_t L, int64_t Np,
                              int n_threads);

int drivemamba_causal_conv1d_silu(const float *x, const int64_t *sx, const float *w, const float *bias, int reverse,
                                  float *out, int64_t out_row, int64_t batch, int64_t L, int64_t d, int64_t K,
                                  int n_threads);

#endif
