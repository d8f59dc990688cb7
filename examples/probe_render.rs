use anygs2mesh::camera::*;
use anygs2mesh::render::*;
use anygs2mesh::scene::*;
use std::time::Instant;
fn main() {
    let p = std::env::args().nth(1).unwrap();
    let (s, _) = load_scene(std::path::Path::new(&p), LoadOptions::default()).unwrap();
    let (lo, hi) = s.robust_bounds(0.005);
    let cams = orbit_cameras(lo, hi, &OrbitSpec { count: 12, width: 256, height: 256, ..Default::default() });
    let st = RenderSettings::default();
    for _ in 0..3 {
        let t = Instant::now();
        let sp = project_scene(&s, &cams[2], &st);
        let t1 = t.elapsed();
        let t = Instant::now();
        let o = render(&s, &cams[2], &st);
        println!("project {:?} render {:?} {}", t1, t.elapsed(), o.intersections + sp.len());
    }
}
