// Rater Feedback Score of a batch of frames (reference: rfs::rfs_frame, f64 like it).
//
// One thread per frame: the rater set arrives padded to 3 raters x 20 points by the host
// (rfs::RaterSet), so a thread computes the raters' local headings at the two horizons (with the
// exact-zero carry), the trust-region test and the score of each of its candidates.

#define STEPS 20
#define RATERS 3

__device__ void heading_at(const double* q, int t, double& ux, double& uy) {
    for (int k = t; k >= 0; --k) {
        double px = k ? q[2 * (k - 1)] : 0.0, py = k ? q[2 * (k - 1) + 1] : 0.0;
        double dx = q[2 * k] - px, dy = q[2 * k + 1] - py;
        double n = sqrt(dx * dx + dy * dy);
        if (n != 0.0) { ux = dx / n; uy = dy / n; return; }
    }
    ux = 1.0; uy = 0.0;
}

extern "C" __global__ void rfs_f64(const double* __restrict__ cand,    // [F, I, 20, 2]
                                   const double* __restrict__ prob,    // [F, I]
                                   const double* __restrict__ raters,  // [F, 3, 20, 2]
                                   const double* __restrict__ labels,  // [F, 3]
                                   const double* __restrict__ v0,      // [F]
                                   double* __restrict__ score,         // [F, I]
                                   unsigned char* __restrict__ inside, // [F, I]
                                   double* __restrict__ rfs,           // [F]
                                   long long frames, int cands) {
    const int horizon[2] = {11, 19};
    for (long long f = blockIdx.x * (long long)blockDim.x + threadIdx.x; f < frames; f += (long long)gridDim.x * blockDim.x) {
        double s = 0.5 + 0.5 * (v0[f] - 1.4) / (11.0 - 1.4);
        s = fmin(fmax(s, 0.5), 1.0);
        const double tau_lat[2] = {1.0 * s, 1.8 * s}, tau_lng[2] = {4.0 * s, 7.2 * s};
        double ux[RATERS][2], uy[RATERS][2];
        for (int p = 0; p < RATERS; ++p)
            for (int k = 0; k < 2; ++k) heading_at(raters + (f * RATERS + p) * STEPS * 2, horizon[k], ux[p][k], uy[p][k]);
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
            double best[2] = {-INFINITY, -INFINITY};
            for (int k = 0; k < 2; ++k)
                for (int p = 0; p < RATERS; ++p) best[k] = fmax(best[k], labels[f * RATERS + p] * pow(0.1, fmax(d[p][k] - 1.0, 0.0)));
            double sc = (best[0] + best[1]) / 2.0;  // summed then halved, as numpy's mean
            if (!within) sc = fmax(sc, 4.0);
            score[f * cands + i] = sc;
            inside[f * cands + i] = within;
            total += prob[f * cands + i] * sc;
        }
        rfs[f] = total;
    }
}
