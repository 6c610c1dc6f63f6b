/* ReLU(LayerNorm(x)) over the last axis for bf16 tensors on a CPU, forward and backward, fp32 math.

PyTorch's CPU LayerNorm backward sums the weight and bias gradients of bf16 inputs in bf16 buffers, one
row at a time, so at 76,800 rows they come out 15-30 % off; and LayerNorm and ReLU are two passes each
way over tensors far larger than the caches. Here each row is read once per pass: the forward writes
ReLU(LayerNorm(x)) and the row's mean and 1/std, the backward recomputes the ReLU mask from x and
writes dx, and the weight and bias gradients are summed in fp32, per thread and then in thread order
(deterministic for a given thread count). The LayerNorm is PyTorch's: biased variance, eps inside the
square root.

Threads: OpenMP, linked against the libgomp that PyTorch has already loaded (same soname), so the
kernel runs on PyTorch's own thread pool and torch.set_num_threads applies to it; a second runtime's
threads would compete with PyTorch's spinning ones for the cores.

Built with -ffp-contract=off so the backward's recomputed pre-activation is bit-identical to the
forward's, whatever the compiler fuses. */

#include <math.h>
#include <omp.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

static inline float bf16_to_float(uint16_t value) {
    uint32_t bits = (uint32_t)value << 16;
    float result;
    memcpy(&result, &bits, sizeof result);
    return result;
}

/* Round to nearest even, as PyTorch's conversion does; NaN stays a quiet NaN. */
static inline uint16_t float_to_bf16(float value) {
    uint32_t bits;
    memcpy(&bits, &value, sizeof bits);
    if ((bits & 0x7fffffffu) > 0x7f800000u) {
        return (uint16_t)((bits >> 16) | 0x0040u);
    }
    bits += 0x7fffu + ((bits >> 16) & 1u);
    return (uint16_t)(bits >> 16);
}

static void normalise_rows(const uint16_t *restrict x, const float *restrict weight,
                           const float *restrict bias, int64_t begin, int64_t end, int64_t channels,
                           float eps, uint16_t *restrict out, float *restrict mean, float *restrict rstd,
                           float *restrict row) {
    for (int64_t r = begin; r < end; ++r) {
        const uint16_t *x_row = x + r * channels;
        float sum = 0.0f;
#pragma omp simd reduction(+ : sum)
        for (int64_t c = 0; c < channels; ++c) {
            row[c] = bf16_to_float(x_row[c]);
            sum += row[c];
        }
        const float row_mean = sum / (float)channels;
        float squares = 0.0f;
#pragma omp simd reduction(+ : squares)
        for (int64_t c = 0; c < channels; ++c) {
            const float centred = row[c] - row_mean;
            squares += centred * centred;
        }
        const float row_rstd = 1.0f / sqrtf(squares / (float)channels + eps);
        uint16_t *out_row = out + r * channels;
#pragma omp simd
        for (int64_t c = 0; c < channels; ++c) {
            const float y = (row[c] - row_mean) * row_rstd * weight[c] + bias[c];
            out_row[c] = float_to_bf16(y < 0.0f ? 0.0f : y);
        }
        mean[r] = row_mean;
        rstd[r] = row_rstd;
    }
}

static void differentiate_rows(const uint16_t *restrict grad_out, const uint16_t *restrict x,
                               const float *restrict mean, const float *restrict rstd,
                               const float *restrict weight, const float *restrict bias, int64_t begin,
                               int64_t end, int64_t channels, uint16_t *restrict grad_x,
                               float *restrict grad_weight, float *restrict grad_bias,
                               float *restrict normalised, float *restrict weighted_grad) {
    for (int64_t r = begin; r < end; ++r) {
        const uint16_t *x_row = x + r * channels, *grad_row = grad_out + r * channels;
        const float row_mean = mean[r], row_rstd = rstd[r];
        float grad_sum = 0.0f, grad_dot = 0.0f;
#pragma omp simd reduction(+ : grad_sum, grad_dot)
        for (int64_t c = 0; c < channels; ++c) {
            const float x_hat = (bf16_to_float(x_row[c]) - row_mean) * row_rstd;
            const float y = x_hat * weight[c] + bias[c];
            const float incoming = bf16_to_float(grad_row[c]);  /* loaded unmasked: AVX2 has no 16-bit masked load */
            const float grad = y > 0.0f ? incoming : 0.0f;
            grad_bias[c] += grad;
            grad_weight[c] += grad * x_hat;
            normalised[c] = x_hat;
            weighted_grad[c] = grad * weight[c];
            grad_sum += weighted_grad[c];
            grad_dot += weighted_grad[c] * x_hat;
        }
        const float mean_grad = grad_sum / (float)channels, mean_dot = grad_dot / (float)channels;
        uint16_t *grad_x_row = grad_x + r * channels;
#pragma omp simd
        for (int64_t c = 0; c < channels; ++c) {
            grad_x_row[c] = float_to_bf16(row_rstd * (weighted_grad[c] - mean_grad - normalised[c] * mean_dot));
        }
    }
}

/* The rows [begin, end) of this thread's even share. */
static void thread_rows(int64_t rows, int64_t *begin, int64_t *end) {
    const int64_t threads = omp_get_num_threads(), thread = omp_get_thread_num();
    const int64_t share = (rows + threads - 1) / threads;
    *begin = thread * share < rows ? thread * share : rows;
    *end = *begin + share < rows ? *begin + share : rows;
}

/* x, out: rows x channels; mean, rstd: rows; on up to `threads` threads (PyTorch's count: OpenMP's is
   per calling thread). Returns 0, or -1 if a scratch buffer cannot be allocated. */
int layer_norm_relu_forward(const uint16_t *restrict x, const float *restrict weight,
                            const float *restrict bias, int64_t rows, int64_t channels, float eps,
                            uint16_t *restrict out, float *restrict mean, float *restrict rstd,
                            int threads) {
    int failed = 0;
#pragma omp parallel num_threads(threads) reduction(| : failed)
    {
        float *row = malloc((size_t)channels * sizeof *row);
        int64_t begin, end;
        thread_rows(rows, &begin, &end);
        if (row == NULL) {
            failed = 1;
        } else {
            normalise_rows(x, weight, bias, begin, end, channels, eps, out, mean, rstd, row);
        }
        free(row);
    }
    return failed ? -1 : 0;
}

/* grad_out, x, grad_x: rows x channels; grad_weight, grad_bias (channels each) are overwritten. Threads
   and the return value as for the forward. Returns 0, or -1 if a scratch buffer cannot be allocated. */
int layer_norm_relu_backward(const uint16_t *restrict grad_out, const uint16_t *restrict x,
                             const float *restrict mean, const float *restrict rstd,
                             const float *restrict weight, const float *restrict bias, int64_t rows,
                             int64_t channels, uint16_t *restrict grad_x, float *restrict grad_weight,
                             float *restrict grad_bias, int threads) {
    /* per thread: weight gradient, bias gradient, two scratch rows; zeroed, so the sums below may run
       over threads the team did not get */
    float *buffers = calloc((size_t)threads * 4 * (size_t)channels, sizeof *buffers);
    if (buffers == NULL) {
        return -1;
    }
#pragma omp parallel num_threads(threads)
    {
        float *own = buffers + (size_t)omp_get_thread_num() * 4 * (size_t)channels;
        int64_t begin, end;
        thread_rows(rows, &begin, &end);
        differentiate_rows(grad_out, x, mean, rstd, weight, bias, begin, end, channels, grad_x, own,
                           own + channels, own + 2 * channels, own + 3 * channels);
    }
    for (int64_t c = 0; c < channels; ++c) {
        float weight_sum = 0.0f, bias_sum = 0.0f;
        for (int t = 0; t < threads; ++t) {
            weight_sum += buffers[(size_t)t * 4 * (size_t)channels + c];
            bias_sum += buffers[(size_t)t * 4 * (size_t)channels + channels + c];
        }
        grad_weight[c] = weight_sum;
        grad_bias[c] = bias_sum;
    }
    free(buffers);
    return 0;
}
