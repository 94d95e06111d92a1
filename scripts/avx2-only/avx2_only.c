/*
 * An LD_PRELOAD shim that hides AVX-512, VNNI (AVX-512 and AVX-VNNI), AMX and AVX-512 BF16/FP16
 * from the process: every CPUID instruction faults (Linux's ARCH_SET_CPUID, on CPUs with CPUID
 * faulting: Intel since Ivy Bridge, AMD Zen 2+ and KVM guests of them; `cpuid_fault` in
 * /proc/cpuinfo) and this handler answers it with those feature bits cleared. Libraries that pick
 * their kernels from CPUID (ONNX Runtime's MLAS, Rust's is_x86_feature_detected!) then run their
 * AVX2 + FMA code, natively: the instruction set of an AVX2 lab PC on the CPU at hand (its
 * timings are this CPU's, not an older one's). glibc chose its string functions before this
 * runs and keeps them. Used by scripts/avx2-only.sh.
 */
#define _GNU_SOURCE
#include <asm/prctl.h>
#include <cpuid.h>
#include <signal.h>
#include <stdint.h>
#include <string.h>
#include <sys/syscall.h>
#include <ucontext.h>
#include <unistd.h>

static long set_cpuid_enabled(int enabled) {
    return syscall(SYS_arch_prctl, ARCH_SET_CPUID, enabled);
}

static void say(const char *text) {
    ssize_t ignored = write(STDERR_FILENO, text, strlen(text));
    (void)ignored;
}

/* Leaf 7 sub-leaf 0: EBX AVX-512 F, DQ, IFMA, PF, ER, CD, BW, VL. */
static const uint32_t LEAF7_EBX_HIDDEN = (1u << 16) | (1u << 17) | (1u << 21) | (1u << 26) |
                                         (1u << 27) | (1u << 28) | (1u << 30) | (1u << 31);
/* ECX: AVX-512 VBMI, VBMI2, VNNI, BITALG, VPOPCNTDQ. */
static const uint32_t LEAF7_ECX_HIDDEN =
    (1u << 1) | (1u << 6) | (1u << 11) | (1u << 12) | (1u << 14);
/* EDX: AVX-512 4VNNIW, 4FMAPS, VP2INTERSECT, AMX-BF16, AVX-512 FP16, AMX-TILE, AMX-INT8. */
static const uint32_t LEAF7_EDX_HIDDEN =
    (1u << 2) | (1u << 3) | (1u << 8) | (1u << 22) | (1u << 23) | (1u << 24) | (1u << 25);
/* Leaf 7 sub-leaf 1 EAX: AVX-VNNI, AVX-512 BF16. */
static const uint32_t LEAF7_1_EAX_HIDDEN = (1u << 4) | (1u << 5);

static void on_fault(int signal_number, siginfo_t *info, void *context) {
    (void)info;
    ucontext_t *user = context;
    greg_t *regs = user->uc_mcontext.gregs;
    const unsigned char *ip = (const unsigned char *)regs[REG_RIP];
    if (ip[0] != 0x0f || ip[1] != 0xa2) {
        /* A real fault: let it happen as it would have. */
        signal(signal_number, SIG_DFL);
        return;
    }
    uint32_t leaf = (uint32_t)regs[REG_RAX], subleaf = (uint32_t)regs[REG_RCX];
    uint32_t eax, ebx, ecx, edx;
    set_cpuid_enabled(1);
    __cpuid_count(leaf, subleaf, eax, ebx, ecx, edx);
    set_cpuid_enabled(0);
    if (leaf == 7 && subleaf == 0) {
        ebx &= ~LEAF7_EBX_HIDDEN;
        ecx &= ~LEAF7_ECX_HIDDEN;
        edx &= ~LEAF7_EDX_HIDDEN;
    } else if (leaf == 7 && subleaf == 1) {
        eax &= ~LEAF7_1_EAX_HIDDEN;
    }
    regs[REG_RAX] = eax;
    regs[REG_RBX] = ebx;
    regs[REG_RCX] = ecx;
    regs[REG_RDX] = edx;
    regs[REG_RIP] += 2;
}

__attribute__((constructor)) static void hide_avx512(void) {
    struct sigaction action;
    memset(&action, 0, sizeof action);
    action.sa_sigaction = on_fault;
    action.sa_flags = SA_SIGINFO;
    sigemptyset(&action.sa_mask);
    if (sigaction(SIGSEGV, &action, NULL) != 0 || set_cpuid_enabled(0) != 0) {
        say("avx2-only: this CPU or kernel cannot fault on CPUID (no cpuid_fault): "
            "the process sees every feature\n");
        _exit(3);
    }
}
