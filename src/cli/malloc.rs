//! The glibc malloc parameters the commands choose for their own process. They are the binary's
//! business: a library must not retune its host's allocator behind its back.

/// Caps glibc's malloc arenas (0 keeps glibc's default, 8 per core); call it before the
/// runtime starts its threads, which is when arenas are made.
pub fn limit_arenas(arenas: u32) {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if let Ok(arenas @ 1..) = libc::c_int::try_from(arenas) {
        set(libc::M_ARENA_MAX, arenas, "M_ARENA_MAX");
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = arenas;
}

/// Keeps freed memory in the process for the next allocation instead of handing it back to the
/// kernel. A training step allocates and frees the same tensors on every layer, several of them
/// above the 32 MiB where glibc's dynamic mmap threshold stops rising; with glibc's defaults each
/// of those is a fresh `mmap` (and a freed heap top is trimmed), so every step faults the same
/// pages in again. Measured on `cptrl train --preset cpu` (benches/README.md,
/// "Whole PPO against Stable-Baselines3"): minor faults 1.3–2.4 M → 0.1 M per 8 updates, system time 5–9 s → 0.6 s,
/// env-steps/s ×1.06–1.10 on flex and ×1.6 on libtorch. The process keeps its peak heap instead of
/// returning it, which a training process, whose peak recurs every update, does anyway.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // Allocations below this come from the heap, which is reused, not from their own mapping.
        set(libc::M_MMAP_THRESHOLD, 256 << 20, "M_MMAP_THRESHOLD");
        // The free top of the heap is returned to the kernel only beyond this…
        set(libc::M_TRIM_THRESHOLD, 1 << 30, "M_TRIM_THRESHOLD");
        // …and grows in steps of this much, not page by page.
        set(libc::M_TOP_PAD, 64 << 20, "M_TOP_PAD");
    }
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set(param: libc::c_int, value: libc::c_int, name: &str) {
    // SAFETY: mallopt only sets an allocator parameter; glibc takes its own lock to do so.
    if unsafe { libc::mallopt(param, value) } != 1 {
        tracing::warn!("glibc refused {name}={value}; keeping its default");
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    /// Minor page faults of the calling thread so far.
    fn thread_minor_faults() -> i64 {
        // SAFETY: getrusage writes into the struct it is given and nothing else.
        let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
        assert_eq!(
            unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut usage) },
            0
        );
        usage.ru_minflt
    }

    #[test]
    fn a_freed_buffer_is_reused_without_faulting_its_pages_in_again() {
        // Above 32 MiB, where glibc's own dynamic threshold stops rising; the order of a conv
        // layer's unfolded input at batch 256.
        const BYTES: usize = 48 << 20;
        const PAGES: i64 = (BYTES / 4096) as i64;
        super::keep_freed_memory();
        let fill = || std::hint::black_box(vec![1u8; BYTES]);
        drop(fill()); // the heap grows once
        let before = thread_minor_faults();
        for _ in 0..20 {
            drop(fill());
        }
        let faults = thread_minor_faults() - before;
        // glibc's defaults map and unmap each buffer afresh, so every page faults every time:
        // without the call above this loop counted 245,780 (20 × 12,288 pages and a few more).
        // Reused, none do but a few of the thread's other allocations.
        assert!(
            faults < PAGES / 4,
            "{faults} faults for 20 buffers of {PAGES} pages"
        );
    }
}
