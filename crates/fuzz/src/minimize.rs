//! Shrink a failing mutant's file while it fails the same way (same class and signature):
//! shortest failing prefix by bisection, then chunk deletions from large to small. Bounded by a
//! number of runs; stalls are not minimised (each attempt costs the whole timeout).

use crate::campaign::execute;
use crate::classify::{Class, Ctx, Outcome};
use crate::kinds::Mutant;
use std::path::Path;

/// The smaller mutant, the file size before and after; `None` when there is nothing to shrink.
pub fn minimize(
    m: &Mutant,
    o: &Outcome,
    work_root: &Path,
    ctx: &Ctx,
    budget: usize,
) -> Option<(Mutant, usize, usize)> {
    if o.class == Class::Stall || m.files.is_empty() {
        return None;
    }
    let mut best = m.clone();
    let before = best.files[0].1.len();
    let mut left = budget;
    let work = work_root.join(format!("work-min-{}", m.id()));
    let fails = |cand: &Mutant, left: &mut usize| -> bool {
        if *left == 0 {
            return false;
        }
        *left -= 1;
        match execute(cand, &work, ctx) {
            Ok(x) => x.class == o.class && x.signature == o.signature,
            Err(_) => false,
        }
    };
    let with = |base: &Mutant, data: Vec<u8>| {
        let mut c = base.clone();
        c.files[0].1 = data;
        c.ops.push("minimised".into());
        c
    };
    // 1. the shortest failing prefix
    let (mut lo, mut hi) = (0usize, before);
    while hi - lo > 1 && left > 0 {
        let mid = lo + (hi - lo) / 2;
        let cand = with(&best, best.files[0].1[..mid].to_vec());
        if fails(&cand, &mut left) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    if hi < before {
        best = with(&best, best.files[0].1[..hi].to_vec());
    }
    // 2. chunk deletions, halving the chunk size
    let mut chunk = best.files[0].1.len() / 2;
    let floor = (best.files[0].1.len() / 64).max(1);
    while chunk >= floor && left > 0 {
        let mut at = 0;
        while at + chunk <= best.files[0].1.len() && left > 0 {
            let mut d = best.files[0].1.clone();
            d.drain(at..at + chunk);
            let cand = with(&best, d);
            if fails(&cand, &mut left) {
                best = cand;
            } else {
                at += chunk;
            }
        }
        chunk /= 2;
    }
    let _ = std::fs::remove_dir_all(&work);
    let after = best.files[0].1.len();
    best.ops.dedup();
    Some((best, before, after))
}
