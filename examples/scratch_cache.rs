use fireflakes::cache::{self, CacheMeta};
use fireflakes::flakes::{Flake, Flakes};
fn main() {
    let mut f = Flakes::new();
    for i in 0..3u32 {
        f.push(Flake {
            p: [i as f32 * 0.1, 1.0, -2.5],
            v: [0.0, 1.25, 0.0],
            temperature: 0.8,
            age: 0.5,
            life: 2.0,
            pscale: 0.01,
            id: i,
        });
    }
    let m = CacheMeta {
        frame: 5,
        with_cd: true,
        ..Default::default()
    };
    for e in ["geo", "bgeo", "usda", "ply"] {
        cache::write(
            std::path::Path::new(&format!("/tmp/cache-scratch.{e}")),
            &f,
            &m,
        )
        .unwrap();
    }
}
