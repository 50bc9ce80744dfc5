//! The report: a table per input kind, the distinct failures, the baselines and notes.

use crate::campaign::Report;
use crate::classify::Class;

fn gib(b: u64) -> String {
    if b >= 1 << 30 && b.is_multiple_of(1 << 30) {
        format!("{} GiB", b >> 30)
    } else {
        format!("{:.0} MiB", b as f64 / (1 << 20) as f64)
    }
}

/// The per-kind table (Markdown-compatible).
pub fn table(r: &Report) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "fireflakes-fuzz: seed {}, {} mutants per kind, children capped at {} of address space (RLIMIT_AS) and {} s wall, {} workers\n\n",
        r.seed,
        r.per_kind,
        gib(r.mem_cap),
        r.timeout_s,
        r.workers
    ));
    let cols: Vec<Class> = Class::ALL.to_vec();
    s.push_str("| kind | seeds | tried |");
    for c in &cols {
        s.push_str(&format!(" {} |", c.name()));
    }
    s.push_str(" max RSS | child s |\n|---|---:|---:|");
    for _ in &cols {
        s.push_str("---:|");
    }
    s.push_str("---:|---:|\n");
    let mut tot = vec![0usize; cols.len()];
    let mut tried = 0;
    for row in &r.rows {
        s.push_str(&format!(
            "| {} | {} | {} |",
            row.kind.name(),
            row.seeds,
            row.tried
        ));
        tried += row.tried;
        for (i, c) in cols.iter().enumerate() {
            let n = row.counts.iter().find(|(k, _)| k == c).map_or(0, |x| x.1);
            tot[i] += n;
            s.push_str(&format!(" {n} |"));
        }
        s.push_str(&format!(
            " {} | {:.0} |\n",
            gib(row.max_rss),
            row.wall_ms as f64 / 1e3
        ));
    }
    s.push_str(&format!("| **total** | | {tried} |"));
    for n in &tot {
        s.push_str(&format!(" {n} |"));
    }
    s.push_str(" | |\n");
    s
}

pub fn text(r: &Report) -> String {
    let mut s = table(r);
    s.push_str("\nexit1 = a golden drift (the gate's verdict, clean); insane = exit 0 with a result that fails its check or an input that must be refused; other = any other exit.\n");
    let refused = r
        .baselines
        .iter()
        .filter(|b| b.outcome.class != Class::Exit0 && b.baseline_ok())
        .count();
    let bad = r.baselines.iter().filter(|b| !b.baseline_ok()).count();
    s.push_str(&format!(
        "\nbaselines (unmutated seeds through the same commands): {} run, {} exit 0, {refused} refused as they must be (the ±2³¹-edge files, by the axis limit), {bad} failed\n",
        r.baselines.len(),
        r.baselines.len() - refused - bad,
    ));
    s.push_str(&format!(
        "\n{} distinct failure(s) (kind, class, signature; count; example; reproducer):\n",
        r.groups.len()
    ));
    for g in &r.groups {
        s.push_str(&format!(
            "\n- [{}] {} ×{}: {}\n  example {}: seed {}; edits: {}\n  detail: {}\n  reproducer: {}/failures/{}/repro.sh\n",
            g.kind.name(),
            g.class.name(),
            g.count,
            g.signature,
            g.example.id,
            g.example.seed,
            g.example.ops.join("; "),
            g.example.outcome.detail,
            r.out,
            g.example.id
        ));
        if let Some((dir, before, after)) = &g.minimized {
            s.push_str(&format!(
                "  minimised: {before} → {after} bytes: {dir}/repro.sh\n"
            ));
        }
        if g.count > 1 {
            let ids: Vec<&str> = g.ids.iter().take(12).map(|x| x.as_str()).collect();
            s.push_str(&format!(
                "  all: {}{}\n",
                ids.join(" "),
                if g.ids.len() > 12 { " …" } else { "" }
            ));
        }
    }
    if !r.notes.is_empty() {
        s.push_str("\nnotes:\n");
        for n in &r.notes {
            s.push_str(&format!("- {n}\n"));
        }
    }
    s.push_str("\nseeds made by:\n");
    for m in &r.seeds_made_by {
        s.push_str(&format!("  {m}\n"));
    }
    s.push_str(&format!("\nwall {:.0} s; output in {}\n", r.wall_s, r.out));
    s
}
