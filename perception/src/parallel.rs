//! Work spread over both cores on candle's own CPU worker pool.
//!
//! candle 0.11 runs its element-wise and reduction kernels on a barrier
//! pool (`candle_core::utils::barrier_pool`: the calling thread plus one
//! worker per further core) whose workers spin for a while after every op
//! before they park. Our kernels ran on rayon's pool instead, so right
//! after a candle op three threads (two rayon workers and candle's
//! spinning one) shared the two cores, and the convolution that followed
//! lost a third of a core until candle's worker parked (about 15% of all
//! CPU samples of a ptp inference, docs/benchmarks.md). On candle's pool
//! the calling thread works too, and the spinning worker is the one that
//! picks up our work.
//!
//! The pool runs one job at a time: a job that started candle ops from the
//! calling thread would wait on itself. So the work given here must be
//! plain slice work (our kernels, the gemm crate on one thread), never
//! candle tensor ops. A `for_each` inside another runs inline.

use std::any::Any;
use std::cell::Cell;
use std::panic::AssertUnwindSafe;
use std::sync::Mutex;

thread_local! {
    /// Whether this thread is inside [`for_each`] (as caller or worker).
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

/// Calls `f` once on every item, the items spread over candle's worker
/// pool (the calling thread included); returns when all are done. Items
/// are handed out in small runs from a shared cursor, so a slow item does
/// not hold up the rest. A panic in `f` is caught inside the pool (the
/// items after it still run) and re-raised here once the pool is done:
/// unwinding through candle's pool would poison its lock and fail every
/// later candle op of the process.
pub fn for_each<T: Send>(items: impl IntoIterator<Item = T>, f: impl Fn(T) + Sync) {
    if INSIDE.get() {
        items.into_iter().for_each(f);
        return;
    }
    let slots: Vec<Mutex<Option<T>>> = items.into_iter().map(|t| Mutex::new(Some(t))).collect();
    let first_panic: Mutex<Option<Box<dyn Any + Send>>> = Mutex::new(None);
    {
        let _inside = Inside::enter();
        candle_core::utils::barrier_pool().execute_chunked(slots.len(), |range| {
            let _inside = Inside::enter();
            for slot in &slots[range] {
                // Every index is handed out once, so each lock is uncontended.
                let item = slot.lock().unwrap_or_else(|e| e.into_inner()).take();
                if let Some(item) = item
                    && let Err(payload) = std::panic::catch_unwind(AssertUnwindSafe(|| f(item)))
                {
                    first_panic
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .get_or_insert(payload);
                }
            }
        });
    }
    if let Some(payload) = first_panic.into_inner().unwrap_or_else(|e| e.into_inner()) {
        std::panic::resume_unwind(payload);
    }
}

/// Marks the thread as inside [`for_each`] until dropped (restoring the
/// previous mark, so a worker's nested marks unwind correctly).
struct Inside(bool);

impl Inside {
    fn enter() -> Inside {
        Inside(INSIDE.replace(true))
    }
}

impl Drop for Inside {
    fn drop(&mut self) {
        INSIDE.set(self.0);
    }
}

/// Maps every item on candle's worker pool; the results in item order.
pub fn map<T: Send, R: Send>(items: impl IntoIterator<Item = T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    let items: Vec<(usize, T)> = items.into_iter().enumerate().collect();
    let results: Vec<Mutex<Option<R>>> = (0..items.len()).map(|_| Mutex::new(None)).collect();
    for_each(items, |(i, item)| {
        let r = f(item);
        *results[i].lock().unwrap_or_else(|e| e.into_inner()) = Some(r);
    });
    results
        .into_iter()
        .map(|r| {
            r.into_inner()
                .unwrap_or_else(|e| e.into_inner())
                .expect("for_each calls f on every item")
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_item_is_visited_once_and_mapped_in_order() {
        let seen: Vec<AtomicUsize> = (0..1000).map(|_| AtomicUsize::new(0)).collect();
        for_each(0..1000usize, |i| {
            seen[i].fetch_add(1, Ordering::Relaxed);
        });
        assert!(seen.iter().all(|s| s.load(Ordering::Relaxed) == 1));
        let squares = map(0..257u64, |i| i * i);
        assert_eq!(squares.len(), 257);
        assert!(squares.iter().enumerate().all(|(i, &s)| s == (i * i) as u64));
        for_each(Vec::<u8>::new(), |_| unreachable!("no items"));
    }

    #[test]
    fn a_for_each_inside_another_runs_inline() {
        let total = AtomicUsize::new(0);
        for_each(0..8usize, |i| {
            for_each(0..i, |_| {
                total.fetch_add(1, Ordering::Relaxed);
            });
        });
        assert_eq!(total.load(Ordering::Relaxed), (0..8).sum::<usize>());
    }

    #[test]
    fn a_panic_in_a_task_reaches_the_caller_and_leaves_candles_pool_working() {
        let done = AtomicUsize::new(0);
        let caught = std::panic::catch_unwind(AssertUnwindSafe(|| {
            for_each(0..64usize, |i| {
                if i == 5 {
                    panic!("task 5 fails");
                }
                done.fetch_add(1, Ordering::Relaxed);
            })
        }));
        let message = caught.expect_err("the panic is re-raised");
        assert_eq!(message.downcast_ref::<&str>(), Some(&"task 5 fails"));
        assert_eq!(done.load(Ordering::Relaxed), 63, "the other tasks still ran");
        // candle's own pooled ops (a large element-wise op) and ours still run.
        let x = candle_core::Tensor::ones(1 << 18, candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
        let total = (&x + &x).unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(total, 2.0 * (1 << 18) as f32);
        assert_eq!(map(0..10u32, |i| i + 1).iter().sum::<u32>(), 55);
    }

    #[test]
    fn mutable_slices_can_be_filled_in_parallel() {
        let mut out = vec![0u32; 64 * 37];
        for_each(out.chunks_mut(37).enumerate(), |(j, row)| {
            row.iter_mut().for_each(|v| *v = j as u32)
        });
        assert!(
            out.chunks(37)
                .enumerate()
                .all(|(j, row)| row.iter().all(|&v| v == j as u32))
        );
    }
}
