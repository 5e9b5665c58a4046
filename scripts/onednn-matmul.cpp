// The library route for bf16 matrix products on AMX: oneDNN's matmul (bf16 inputs, f32
// output, one thread) at the shapes of `macflow bench matmul`, for docs/benchmarks.md.
// Build and run (Debian: apt-get install libdnnl-dev): scripts/bench-bf16 does it when the
// headers are present; by hand: g++ -O2 -o onednn-matmul scripts/onednn-matmul.cpp -ldnnl &&
// OMP_NUM_THREADS=1 ./onednn-matmul. Weights are reordered to the layout oneDNN picks once,
// outside the timing (its best case); "convert=1" adds the f32 -> bf16 reorder of the left
// operand to each product.
#include <oneapi/dnnl/dnnl.hpp>
#include <chrono>
#include <cstdio>
#include <vector>
using namespace dnnl;
int main(int argc, char** argv) {
    engine eng(engine::kind::cpu, 0);
    stream s(eng);
    int shapes[][3] = {{64,512,512},{256,512,512},{1536,512,512},{512,256,512},{512,1536,512}};
    for (auto& sh : shapes) {
        int M = sh[0], K = sh[1], N = sh[2];
        memory::desc a_f32({M, K}, memory::data_type::f32, memory::format_tag::ab);
        memory::desc a_bf({M, K}, memory::data_type::bf16, memory::format_tag::ab);
        memory::desc b_any({K, N}, memory::data_type::bf16, memory::format_tag::any);
        memory::desc b_f32({K, N}, memory::data_type::f32, memory::format_tag::ab);
        memory::desc c_md({M, N}, memory::data_type::f32, memory::format_tag::ab);
        auto pd = matmul::primitive_desc(matmul::desc(a_bf, b_any, c_md), eng);
        auto mm = matmul(pd);
        std::vector<float> av(M * K, 0.5f), bv(K * N, 0.25f), cv(M * N);
        memory A32(a_f32, eng, av.data()), B32(b_f32, eng, bv.data()), C(c_md, eng, cv.data());
        memory A(a_bf, eng), B(pd.weights_desc(), eng);
        reorder(B32, B).execute(s, B32, B);
        auto ra = reorder(A32, A);
        auto run = [&](bool convert) {
            if (convert) ra.execute(s, A32, A);
            mm.execute(s, {{DNNL_ARG_SRC, A}, {DNNL_ARG_WEIGHTS, B}, {DNNL_ARG_DST, C}});
        };
        for (int i = 0; i < 5; i++) run(true);
        int reps = 50;
        for (int convert = 0; convert < 2; convert++) {
            auto t0 = std::chrono::steady_clock::now();
            for (int i = 0; i < reps; i++) run(convert);
            s.wait();
            double sec = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / reps;
            printf("%d x %d x %d convert=%d: %.1f GFLOP/s (%.1f us)\n", M, K, N, convert, 2.0 * M * K * N / sec / 1e9, sec * 1e6);
        }
    }
}
