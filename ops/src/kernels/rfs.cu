// Rater Feedback Score of a batch of frames (reference: rfs::rfs_frame, f64 like it).
//
// One thread per frame: the rater set arrives padded to 3 raters x 20 points by the host
// (rfs::RaterSet), so a thread computes the raters' local headings at the two horizons (with the
// exact-zero carry), the trust-region test and the score of each of its candidates.

// Constants (RFS_*) and rfs_heading / rfs_speed_scale come from the generated header and
// rfs_rules.cuh, compiled before this file.
#define STEPS RFS_STEPS
#define RATERS RFS_RATERS

extern "C" __global__ void rfs_f64(const double* __restrict__ cand,    // [F, I, 20, 2]
                                   const double* __restrict__ prob,    // [F, I]
                                   const double* __restrict__ raters,  // [F, 3, 20, 2]
                                   const double* __restrict__ labels,  // [F, 3]
                                   const double* __restrict__ v0,      // [F]
                                   double* __restrict__ score,         // [F, I]
                                   unsigned char* __restrict__ inside, // [F, I]
                                   double* __restrict__ rfs,           // [F]
                                   long long frames, int cands) {
    const int horizon[2] = {RFS_HORIZON_3S, RFS_HORIZON_5S};
    for (long long f = blockIdx.x * (long long)blockDim.x + threadIdx.x; f < frames; f += (long long)gridDim.x * blockDim.x) {
        const double s = rfs_speed_scale(v0[f]);
        const double tau_lat[2] = {RFS_TAU_LAT_3S * s, RFS_TAU_LAT_5S * s}, tau_lng[2] = {RFS_TAU_LNG_3S * s, RFS_TAU_LNG_5S * s};
        double ux[RATERS][2], uy[RATERS][2];
        for (int p = 0; p < RATERS; ++p)
            for (int k = 0; k < 2; ++k) rfs_heading<double>(raters + (f * RATERS + p) * STEPS * 2, horizon[k], ux[p][k], uy[p][k]);
        double total = 0.0;
        for (int i = 0; i < cands; ++i) {
            const double* c = cand + (f * cands + i) * STEPS * 2;
            double d[RATERS][2];
            bool within = false;
            for (int p = 0; p < RATERS; ++p) {
                const double* q = raters + (f * RATERS + p) * STEPS * 2;
                for (int k = 0; k < 2; ++k) {
                    const int t = horizon[k];
                    const double ex = c[2 * t] - q[2 * t], ey = c[2 * t + 1] - q[2 * t + 1];
                    const double lng = fabs(ex * ux[p][k] + ey * uy[p][k]);
                    const double lat = fabs(-ex * uy[p][k] + ey * ux[p][k]);
                    d[p][k] = fmax(lng / tau_lng[k], lat / tau_lat[k]);
                }
                within = within || (d[p][0] <= 1.0 && d[p][1] <= 1.0);
            }
            // NVRTC has no <math.h> and so no INFINITY: -inf from its bits.
            const double neg_inf = __longlong_as_double(0xfff0000000000000LL);
            double best[2] = {neg_inf, neg_inf};
            for (int k = 0; k < 2; ++k)
                for (int p = 0; p < RATERS; ++p) best[k] = fmax(best[k], labels[f * RATERS + p] * pow(RFS_SCORE_BASE, fmax(d[p][k] - 1.0, 0.0)));
            double sc = (best[0] + best[1]) / 2.0;  // summed then halved, as numpy's mean
            if (!within) sc = fmax(sc, RFS_FLOOR);
            score[f * cands + i] = sc;
            inside[f * cands + i] = within;
            total += prob[f * cands + i] * sc;
        }
        rfs[f] = total;
    }
}
