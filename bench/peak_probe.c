// int8 peak probe. Best of REPS repetitions of: the clock from a dependent imul chain (3-cycle
// latency on Intel and AMD cores); VPDPBUSD throughput with 12 independent accumulators
// (latency 5 x 2 ports < 12); AMX TDPBUSD with 4 accumulator tiles. Preemption on a shared
// machine only lowers a rate, so the best repetition is the closest to the hardware's.
// Built at run time by bench/machine.py (compiled_peak_probe), which picks the vector ISA
// with -D: VEC, SET1, ZERO, DPBUSD, ADD, LANES_MACS (MACs per instruction), and WITH_AMX.
#include <immintrin.h>
#include <stdio.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>
#include <sys/syscall.h>
static double now(void){struct timespec t;clock_gettime(CLOCK_MONOTONIC,&t);return t.tv_sec+t.tv_nsec*1e-9;}
#define DP(c) c = DPBUSD(c, a, b)
int main(int argc, char** argv){
  long iters = argc > 1 ? atol(argv[1]) : 20000000L;
  int reps = argc > 2 ? atoi(argv[2]) : 5;
  double ghz = 0, vnni = 0, amx = -1; int ok = 1;
  for (int rep = 0; rep < reps; rep++) {
    long x = 1, y = 3; double t0 = now();
    for (long i = 0; i < iters; i++) {
      __asm__ volatile("imul %1, %0\n\timul %1, %0\n\timul %1, %0\n\timul %1, %0" : "+r"(x) : "r"(y));
    }
    double g = iters * 12.0 / (now() - t0) / 1e9; if (g > ghz) ghz = g;
    VEC a = SET1(1), b = SET1(2);
    VEC c0=ZERO,c1=ZERO,c2=ZERO,c3=ZERO,c4=ZERO,c5=ZERO,c6=ZERO,c7=ZERO,c8=ZERO,c9=ZERO,c10=ZERO,c11=ZERO;
    t0 = now();
    for (long i = 0; i < iters; i++) { DP(c0);DP(c1);DP(c2);DP(c3);DP(c4);DP(c5);DP(c6);DP(c7);DP(c8);DP(c9);DP(c10);DP(c11); }
    double v = iters * 12.0 * LANES_MACS / (now() - t0) / 1e9; if (v > vnni) vnni = v;
    VEC s = ADD(ADD(ADD(c0,c1),ADD(c2,c3)),ADD(ADD(ADD(c4,c5),ADD(c6,c7)),ADD(ADD(c8,c9),ADD(c10,c11))));
    int32_t lanes[16]; memcpy(lanes, &s, sizeof(int32_t) * (LANES_MACS / 4)); ok &= lanes[0] != 0;
#ifdef WITH_AMX
    typedef struct { uint8_t palette, start; uint8_t r[14]; uint16_t colsb[16]; uint8_t rows[16]; } cfg_t;
    if (syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XTILEDATA */) == 0) {
      cfg_t cfg; memset(&cfg, 0, sizeof cfg); cfg.palette = 1;
      for (int i = 0; i < 8; i++) { cfg.colsb[i] = 64; cfg.rows[i] = 16; }
      _tile_loadconfig(&cfg);
      static int8_t buf[16 * 64]; memset(buf, 1, sizeof buf);
      _tile_loadd(4, buf, 64); _tile_loadd(5, buf, 64); _tile_loadd(6, buf, 64); _tile_loadd(7, buf, 64);
      _tile_zero(0); _tile_zero(1); _tile_zero(2); _tile_zero(3);
      long n = iters / 8; t0 = now();
      for (long i = 0; i < n; i++) { _tile_dpbusd(0,4,6); _tile_dpbusd(1,4,7); _tile_dpbusd(2,5,6); _tile_dpbusd(3,5,7); }
      double m = n * 4.0 * 16 * 16 * 64 / (now() - t0) / 1e9; if (m > amx) amx = m;
      _tile_release();
    }
#endif
  }
  printf("{\"clock_ghz\": %.3f, \"vnni_gmacs\": %.2f, \"amx_gmacs\": %.1f, \"lanes_ok\": %d}\n",
         ghz, vnni, amx, ok);
  return 0;
}
