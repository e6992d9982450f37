//! The pool allocator's bookkeeping on its own, without a model: so that Miri can run it over
//! every pointer the TLSF pool hands out, grows, shrinks, moves to the system allocator and
//! takes back (`MIRIFLAGS=-Zmiri-disable-stacked-borrows cargo +nightly miri test --test
//! pool`; with borrow tracking on, Miri is too slow on the pool's 2 MiB region: README
//! "Reliability").
//! One test: the pool is process-wide.

use nexo::alloc::{pool_stats, reserve_pool, thread_counters, tract_scope};

#[test]
fn pool_serves_grows_falls_back_and_routes_frees_by_address() {
    assert!(nexo::alloc::installed());
    // Memory from before the pool: must go back to the system allocator later.
    let early: Vec<u64> = (0..100).collect();
    assert_eq!(pool_stats().reserved, 0);
    assert!(reserve_pool(1000, false).is_err(), "below 1 MiB is refused");
    let r = reserve_pool(1 << 20, false).unwrap();
    assert!(r.reserved >= 1 << 20);
    let base = pool_stats();

    // Many sizes and alignments, written end to end (an overlap or short block would be
    // caught by Miri, or by the content checks below).
    let mut blocks: Vec<Vec<u8>> = Vec::new();
    for i in 0..64usize {
        let n = 1 + (i * 977) % 5000;
        blocks.push(vec![i as u8; n]);
    }
    #[repr(align(64))]
    struct Line([u8; 64]);
    #[repr(align(4096))]
    struct Page([u8; 4096]);
    let lines: Vec<Box<Line>> = (0..8).map(|i| Box::new(Line([i; 64]))).collect();
    let page = Box::new(Page([9; 4096]));
    assert_eq!(&*lines[3] as *const Line as usize % 64, 0);
    assert_eq!(&*page as *const Page as usize % 4096, 0);
    assert!(lines.iter().enumerate().all(|(i, l)| l.0[63] == i as u8) && page.0[4095] == 9);
    for (i, b) in blocks.iter().enumerate() {
        assert!(b.iter().all(|&x| x == i as u8));
    }
    let mid = pool_stats();
    assert!(mid.allocations >= base.allocations + 64 + 9);
    assert!(mid.in_use > base.in_use && mid.peak >= mid.in_use);
    assert_eq!(mid.fallbacks, base.fallbacks);

    // realloc in the pool: grow and shrink keep the contents.
    let mut v: Vec<u32> = (0..10).collect();
    for k in 0..6 {
        v.extend(0..(100 << k));
        v.truncate(10 + (50 << k));
        v.shrink_to_fit();
        assert_eq!(&v[..10], &(0..10).collect::<Vec<u32>>()[..]);
    }
    // Exhaust the pool: a request larger than the whole pool (2 MiB, the reservation rounds
    // 1 MiB up) cannot come from it and falls back to the system allocator (counted); growing
    // a pool block past the pool moves it there. Only the ends of the large blocks are
    // written: filling megabytes byte by byte is what made this test too slow for Miri, and
    // the bookkeeping under test does not depend on it.
    let before = thread_counters();
    let mut big: Vec<u8> = Vec::with_capacity(3 << 20);
    big.push(5);
    let mut grown = vec![1u8; 1000];
    grown.reserve_exact(3 << 20);
    grown.push(2);
    assert!(pool_stats().fallbacks >= mid.fallbacks + 2);
    assert!(thread_counters().since(&before).system >= 2);
    assert_eq!((big[0], grown[999], grown[1000]), (5, 1, 2));
    drop((big, grown));

    // Attribution: allocations inside tract_scope count as tract's, not nexo's.
    let c0 = thread_counters();
    let t = tract_scope(|| vec![0u8; 100]);
    let c1 = thread_counters().since(&c0);
    assert_eq!((c1.tract, c1.own), (1, 0));
    drop(t);

    // Everything back: in_use returns to where it was once the blocks are gone, and the
    // pre-pool vector is freed by the system allocator.
    drop((blocks, lines, page, v));
    assert_eq!(early.iter().sum::<u64>(), 4950);
    drop(early);
    // (A little slack: the test harness's own threads may hold a few bytes meanwhile.)
    let end = pool_stats();
    assert!(end.in_use <= base.in_use + 4096, "{end:?} vs {base:?}");
    // The pool is reusable after frees: a block as large as most of it fits again.
    let mut again: Vec<u8> = Vec::with_capacity(700 << 10);
    again.push(3);
    assert_eq!(pool_stats().fallbacks, end.fallbacks);
    drop(again);
}
