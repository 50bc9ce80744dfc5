use fireflakes::field::{FireFrame, IndexBox, Transform};
use fireflakes::vdb;
use std::time::Instant;
fn main() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("blob.vdb");
    let bbox = IndexBox::from_dims([65, 130, 130]);
    let mut f = FireFrame::zeroed(1, bbox, Transform::uniform(1.0 / 128.0));
    let d = f.dims;
    for n in 0..d.len() {
        let [i, j, k] = d.ijk(n);
        let q = ((i as f32 - 32.) / 32.).powi(2)
            + ((j as f32 - 65.) / 65.).powi(2)
            + ((k as f32 - 65.) / 65.).powi(2);
        if q < 0.8 {
            f.density[n] = 1.0 - q;
            f.temperature[n] = q;
            f.vel[0][n] = q;
            f.vel[1][n] = 1.0;
            f.vel[2][n] = 2.0 * q;
        }
    }
    vdb::write_fire_frame(&path, &f, &vdb::WriteOptions::default()).unwrap();
    vdb::set_isolated_validation(false);
    for _ in 0..3 {
        let t = Instant::now();
        let s = vdb::bench_bare_read(&path).unwrap();
        let tb = t.elapsed();
        let t = Instant::now();
        let g = vdb::list_grids(&path).unwrap();
        let tl = t.elapsed();
        let t = Instant::now();
        let h = vdb::check_header(&path).unwrap();
        let th = t.elapsed();
        let t = Instant::now();
        let fr = vdb::read_frame(&path, &Default::default()).unwrap();
        let tr = t.elapsed();
        let t = Instant::now();
        drop(fr);
        let td = t.elapsed();
        let t = Instant::now();
        vdb::validate(&path).unwrap();
        let tv = t.elapsed();
        let t = Instant::now();
        let z = FireFrame::zeroed(1, bbox, Transform::uniform(1.0));
        let tz = t.elapsed();
        drop(z);
        println!("bare {tb:?} list {tl:?} header {th:?} read_frame {tr:?} drop {td:?} validate(trusted) {tv:?} zeroed {tz:?} {} {} {s}", g.len(), h.1.len());
        vdb::set_isolated_validation(true);
        let t = Instant::now();
        vdb::validate(&path).unwrap();
        println!("validate isolated {:?}", t.elapsed());
        vdb::set_isolated_validation(false);
    }
}
