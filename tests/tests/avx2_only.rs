//! `scripts/avx2-only.sh`, the AVX2 lab PC's instruction set on this CPU: a program run under
//! it reads CPUID without AVX-512 and VNNI, one run without it reads what the CPU has.
//! Meaningful only on a CPU with AVX-512F and CPUID faulting (`cpuid_fault`); elsewhere the
//! test says so and checks only that the script refuses or runs.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the repository")
        .to_path_buf()
}

/// Compiles a C program that prints CPUID leaf 7's AVX-512F (EBX bit 16) and AVX-512 VNNI
/// (ECX bit 11) bits, as `avx512f=B vnni=B`.
fn cpuid_probe(dir: &Path) -> PathBuf {
    let source = dir.join("probe.c");
    std::fs::write(
        &source,
        "#include <cpuid.h>\n#include <stdio.h>\nint main(void) { unsigned a, b, c, d;\n\
         __cpuid_count(7, 0, a, b, c, d); printf(\"avx512f=%u vnni=%u\\n\", (b >> 16) & 1, (c >> 11) & 1);\n\
         return 0; }\n",
    )
    .unwrap();
    let binary = dir.join("probe");
    let status = Command::new("cc")
        .arg("-O1")
        .arg("-o")
        .arg(&binary)
        .arg(&source)
        .status()
        .expect("cc (the script needs it too)");
    assert!(status.success(), "compiling the CPUID probe");
    binary
}

#[test]
fn a_program_under_the_script_sees_no_avx512_and_no_vnni() {
    let dir = std::env::temp_dir().join(format!("pptac-avx2-only-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let probe = cpuid_probe(&dir);
    let plain = Command::new(&probe).output().unwrap();
    let plain = String::from_utf8_lossy(&plain.stdout).trim().to_owned();
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let masked = Command::new(repo_root().join("scripts/avx2-only.sh"))
        .arg(&probe)
        .env("PPTAC_CACHE", dir.join("cache"))
        .output()
        .unwrap();
    let masked_out = String::from_utf8_lossy(&masked.stdout).trim().to_owned();
    let has = |flag: &str| cpuinfo.split_whitespace().any(|word| word == flag);
    if !(has("avx512f") && has("cpuid_fault")) {
        eprintln!(
            "this CPU lacks AVX-512F or CPUID faulting: plain {plain:?}; under the script \
             {masked_out:?} (status {:?}, {})",
            masked.status.code(),
            String::from_utf8_lossy(&masked.stderr).trim()
        );
        assert!(
            masked.status.success() || masked.status.code() == Some(3),
            "the script either runs the program or refuses with status 3"
        );
        return;
    }
    assert!(
        plain.starts_with("avx512f=1"),
        "without the script: {plain}"
    );
    assert!(masked.status.success(), "{masked:?}");
    assert_eq!(masked_out, "avx512f=0 vnni=0");
    std::fs::remove_dir_all(&dir).ok();
}
