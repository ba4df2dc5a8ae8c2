//! The fixed heap: one region reserved (and pre-faulted) at start, managed
//! by a bounded-time TLSF allocator (the `rlsf` crate), as the process's
//! global allocator.
//!
//! Owns [`FixedHeap`]. Until [`FixedHeap::reserve`] is called it forwards to
//! the system allocator; after, every allocation comes from the region in
//! O(1) time, so steady state takes no new pages from the OS (tract's
//! per-frame allocations included). Memory the system gave before the
//! reservation is still returned to it (a pointer outside the region is the
//! system's). When the region is exhausted the allocation falls back to the
//! system and is counted ([`FixedHeap::overflows`]): `statedrive run`
//! refuses to drive when warm-up needed more than the region, with an error
//! that names the size to configure. Never panics; the lock is a spin lock
//! held only for the TLSF operation itself.

#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::UnsafeCell;
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

type Pool = rlsf::Tlsf<'static, u32, u16, 28, 16>;

/// A global allocator over a region reserved at start.
pub struct FixedHeap {
    lock: AtomicBool,
    tlsf: UnsafeCell<Pool>,
    start: AtomicUsize,
    end: AtomicUsize,
    in_use: AtomicUsize,
    peak: AtomicUsize,
    overflows: AtomicU64,
}

// SAFETY: the only non-`Sync` field is the TLSF state in its `UnsafeCell`,
// and it is only touched inside `with_pool`, while the spin lock `lock` is
// held (acquired with `Acquire`, released with `Release`), so no two
// threads ever reach it at once; every other field is an atomic.
unsafe impl Sync for FixedHeap {}

/// The heap could not be reserved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HeapError {
    /// Already reserved.
    #[error("the fixed heap is already reserved")]
    AlreadyReserved,
    /// The OS refused the region.
    #[error("cannot reserve a {mib} MiB fixed heap: {reason}")]
    Reserve {
        /// Size asked for.
        mib: usize,
        /// The OS's reason.
        reason: String,
    },
}

impl Default for FixedHeap {
    fn default() -> Self {
        FixedHeap::new()
    }
}

impl FixedHeap {
    /// A heap that forwards to the system until reserved.
    pub const fn new() -> FixedHeap {
        FixedHeap {
            lock: AtomicBool::new(false),
            tlsf: UnsafeCell::new(Pool::new()),
            start: AtomicUsize::new(0),
            end: AtomicUsize::new(0),
            in_use: AtomicUsize::new(0),
            peak: AtomicUsize::new(0),
            overflows: AtomicU64::new(0),
        }
    }

    fn with_pool<R>(&self, f: impl FnOnce(&mut Pool) -> R) -> R {
        while self
            .lock
            .compare_exchange_weak(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            std::hint::spin_loop();
        }
        // SAFETY: the lock gives exclusive access to the pool.
        let r = f(unsafe { &mut *self.tlsf.get() });
        self.lock.store(false, Ordering::Release);
        r
    }

    fn owns(&self, ptr: *mut u8) -> bool {
        let p = ptr as usize;
        p >= self.start.load(Ordering::Relaxed) && p < self.end.load(Ordering::Relaxed)
    }

    /// Reserve `mib` MiB, pre-faulted (`MAP_POPULATE`), and serve every
    /// later allocation from it.
    pub fn reserve(&self, mib: usize) -> Result<(), HeapError> {
        if self.end.load(Ordering::Relaxed) != 0 {
            return Err(HeapError::AlreadyReserved);
        }
        let len = mib
            .checked_mul(1 << 20)
            .filter(|&l| l > 0)
            .ok_or(HeapError::Reserve {
                mib,
                reason: "size out of range".into(),
            })?;
        // SAFETY: an anonymous private mapping; the result is checked.
        let ptr = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_POPULATE,
                -1,
                0,
            )
        };
        if ptr == libc::MAP_FAILED {
            return Err(HeapError::Reserve {
                mib,
                reason: std::io::Error::last_os_error().to_string(),
            });
        }
        let block = NonNull::slice_from_raw_parts(
            NonNull::new(ptr as *mut u8).ok_or(HeapError::Reserve {
                mib,
                reason: "null mapping".into(),
            })?,
            len,
        );
        // SAFETY: the mapping lives for the rest of the process and is given
        // to the pool alone.
        self.with_pool(|pool| unsafe { pool.insert_free_block_ptr(block) });
        self.start.store(ptr as usize, Ordering::Relaxed);
        self.end.store(ptr as usize + len, Ordering::Release);
        Ok(())
    }

    /// Whether a region is reserved.
    pub fn reserved_bytes(&self) -> usize {
        self.end.load(Ordering::Relaxed) - self.start.load(Ordering::Relaxed)
    }

    /// Bytes allocated from the region now.
    pub fn in_use(&self) -> usize {
        self.in_use.load(Ordering::Relaxed)
    }

    /// Most bytes ever allocated from the region at once.
    pub fn peak(&self) -> usize {
        self.peak.load(Ordering::Relaxed)
    }

    /// Allocations the region could not hold (served by the system instead).
    pub fn overflows(&self) -> u64 {
        self.overflows.load(Ordering::Relaxed)
    }
}

// SAFETY: `alloc` returns either a block the TLSF pool carved from the
// reserved region with the caller's size and alignment, or the system
// allocator's answer for the same layout; `dealloc` hands a pointer back to
// whichever gave it (`owns` tells the region's address range from the
// system's, and the range is fixed once reserved), with the layout the
// caller allocated it with. Neither path allocates or panics, so the
// allocator never re-enters itself.
unsafe impl GlobalAlloc for FixedHeap {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if self.end.load(Ordering::Acquire) != 0 {
            if let Some(p) = self.with_pool(|pool| pool.allocate(layout)) {
                let now = self.in_use.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
                self.peak.fetch_max(now, Ordering::Relaxed);
                return p.as_ptr();
            }
            self.overflows.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if self.owns(ptr) {
            self.in_use.fetch_sub(layout.size(), Ordering::Relaxed);
            // SAFETY: `ptr` came from this pool with this layout's alignment.
            self.with_pool(|pool| unsafe {
                pool.deallocate(NonNull::new_unchecked(ptr), layout.align())
            });
        } else {
            // SAFETY: not ours, so the system's, with this layout.
            unsafe { System.dealloc(ptr, layout) }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serves_from_the_region_then_falls_back_and_counts() {
        let heap = FixedHeap::new();
        let small = Layout::from_size_align(1024, 16).unwrap();
        // Before the reservation: the system's.
        let p = unsafe { heap.alloc(small) };
        assert!(!p.is_null() && !heap.owns(p));
        unsafe { heap.dealloc(p, small) };
        heap.reserve(1).unwrap();
        assert_eq!(heap.reserve(1), Err(HeapError::AlreadyReserved));
        assert_eq!(heap.reserved_bytes(), 1 << 20);
        let mut ours = Vec::new();
        loop {
            let p = unsafe { heap.alloc(small) };
            assert!(!p.is_null());
            if !heap.owns(p) {
                // Exhausted: the system served it, and it was counted.
                assert_eq!(heap.overflows(), 1);
                unsafe { heap.dealloc(p, small) };
                break;
            }
            assert_eq!(p as usize % 16, 0);
            ours.push(p);
        }
        assert!(ours.len() > 900, "{} blocks of 1 KiB in 1 MiB", ours.len());
        assert_eq!(heap.in_use(), ours.len() * 1024);
        for p in ours.drain(..) {
            unsafe { heap.dealloc(p, small) };
        }
        assert_eq!(heap.in_use(), 0);
        // Freed blocks coalesce: a big block fits again.
        let big = Layout::from_size_align(512 << 10, 64).unwrap();
        let p = unsafe { heap.alloc(big) };
        assert!(heap.owns(p));
        unsafe { heap.dealloc(p, big) };
    }
}
