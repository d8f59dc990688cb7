//! The backward pass of the differentiable render: gsplat's own gradients on brush's
//! reference cases (`../shared/data/golden/grads`), finite differences in f64 on random
//! scenes, agreement with the product forward pass, and thread-count determinism.

mod common;

use anygs2mesh::camera::Camera;
use anygs2mesh::render::grad::{self, GaussianParams, GradSettings, SH_STORED, SplatExtent, ViewDirGradient};
use anygs2mesh::render::{RenderSettings, render};
use glam::{Mat3, Vec3};
use rand::{Rng, SeedableRng};

fn compare(name: &str, ours: &[f32], reference: &[f32], atol: f32) {
    common::assert_close(name, ours, reference, common::Tolerance::Abs(atol));
}

fn check_golden(case: &str) {
    let t = common::read_safetensors(&common::data_dir().join("golden/grads").join(format!("{case}_grads.safetensors")));
    let params = common::golden_params(&t);
    let n = params.len();
    // The reference comes from an early gsplat: constant view direction, three-sigma tiles.
    let settings = GradSettings { render: RenderSettings::default(), sh_degree: 3, view_dir: ViewDirGradient::Detached, extent: SplatExtent::ThreeSigmaTiles };
    let cam = common::golden_camera();
    let fwd = grad::forward(&params, &cam, &settings);
    assert_eq!(fwd.splats.len(), n, "{case}: every Gaussian is visible");
    // Forward: the image gsplat rendered.
    let img = &t["out_img"].data;
    let mut ours_img = Vec::with_capacity(img.len());
    for p in 0..82 * 123 {
        ours_img.extend_from_slice(&fwd.rgb[3 * p..3 * p + 3]);
        ours_img.push(fwd.alpha[p]);
    }
    compare(&format!("{case} out_img"), &ours_img, img, 1e-5);
    // Screen quantities.
    let mut xys = vec![0f32; 2 * n];
    let mut conics = vec![0f32; 3 * n];
    for sp in &fwd.splats {
        let i = sp.index as usize;
        xys[2 * i..2 * i + 2].copy_from_slice(&sp.mean);
        conics[3 * i..3 * i + 3].copy_from_slice(&sp.conic);
    }
    compare(&format!("{case} xys"), &xys, &t["xys"].data, 1e-4);
    compare(&format!("{case} conics"), &conics, &t["conics"].data, 1e-5);
    // Backward from gsplat's upstream gradient.
    let v = &t["v_out_img"].data;
    let v_rgb: Vec<f32> = (0..82 * 123).flat_map(|p| [v[4 * p], v[4 * p + 1], v[4 * p + 2]]).collect();
    let v_alpha: Vec<f32> = (0..82 * 123).map(|p| v[4 * p + 3]).collect();
    let g = grad::backward(&params, &fwd, &v_rgb, Some(&v_alpha));
    let flat = |v: &[[f32; 2]]| v.iter().flatten().copied().collect::<Vec<_>>();
    compare(&format!("{case} v_xy"), &flat(&g.mean2d), &t["v_xy"].data, 1e-6);
    compare(&format!("{case} v_conics"), &g.conic.iter().flatten().copied().collect::<Vec<_>>(), &t["v_conics"].data, 1e-5);
    compare(&format!("{case} v_means"), &g.params.means.iter().flatten().copied().collect::<Vec<_>>(), &t["v_means"].data, 1e-5);
    compare(&format!("{case} v_scales"), &g.params.log_scales.iter().flatten().copied().collect::<Vec<_>>(), &t["v_scales"].data, 1e-5);
    compare(&format!("{case} v_quats"), &g.params.quats.iter().flatten().copied().collect::<Vec<_>>(), &t["v_quats"].data, 1e-5);
    compare(&format!("{case} v_opacities"), &g.params.opacity_logits, &t["v_opacities"].data, 1e-5);
    compare(&format!("{case} v_coeffs"), &g.params.sh.iter().flatten().copied().collect::<Vec<_>>(), &t["v_coeffs"].data, 1e-5);
}

#[test]
fn tiny_case_gradients_match_gsplat() {
    check_golden("tiny_case");
}

#[test]
fn basic_case_gradients_match_gsplat() {
    check_golden("basic_case");
}

/// A small random scene in front of a 40x32 camera: Gaussians spread through the view,
/// some straddling the near plane or behind the camera, opacity `opaque` or translucent.
fn random_params(rng: &mut impl Rng, n: usize, opaque: bool) -> GaussianParams<f64> {
    let mut p = GaussianParams::<f64>::zeros(0);
    for _ in 0..n {
        // Camera at z = -2: some centres behind it (culled), some just past the near plane.
        let z = rng.random_range(-2.6..4.0);
        p.means.push([rng.random_range(-1.2..1.2), rng.random_range(-1.0..1.0), z]);
        p.log_scales.push(std::array::from_fn(|_| rng.random_range(-2.6f64..-1.2)));
        p.quats.push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        p.opacity_logits.push(if opaque { rng.random_range(2.0..6.0) } else { rng.random_range(-2.0..0.5) });
        for _ in 0..SH_STORED {
            p.sh.push(std::array::from_fn(|_| rng.random_range(-0.6..0.6)));
        }
    }
    p
}

fn fd_camera() -> Camera {
    Camera::from_cam_to_world("fd".into(), 40, 32, [34.0, 33.0, 20.3, 15.8], Mat3::IDENTITY, Vec3::new(0.02, -0.03, -2.0))
}

/// A fixed smooth loss: `sum(w_rgb * rgb) + sum(w_a * alpha)`, plus a quadratic term so
/// second-order structure shows.
fn loss(fwd: &grad::Forward<f64>, w_rgb: &[f64], w_a: &[f64]) -> f64 {
    let a: f64 = fwd.rgb.iter().zip(w_rgb).map(|(x, w)| w * x + 0.5 * x * x).sum();
    let b: f64 = fwd.alpha.iter().zip(w_a).map(|(x, w)| w * x).sum();
    a + b
}

fn fd_check(seed: u64, opaque: bool, sh_degree: u32) {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let cam = fd_camera();
    let params = random_params(&mut rng, 12, opaque);
    let settings = GradSettings { render: RenderSettings { background: [0.2, 0.5, 0.7], ..Default::default() }, sh_degree, ..Default::default() };
    let npx = (cam.width * cam.height) as usize;
    let w_rgb: Vec<f64> = (0..3 * npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    let w_a: Vec<f64> = (0..npx).map(|_| rng.random_range(-1.0..1.0)).collect();
    let fwd = grad::forward(&params, &cam, &settings);
    let v_rgb: Vec<f64> = fwd.rgb.iter().zip(&w_rgb).map(|(x, w)| w + x).collect();
    let g = grad::backward(&params, &fwd, &v_rgb, Some(&w_a));
    let visible = fwd.splats.len();
    assert!(visible >= 4, "seed {seed}: only {visible} Gaussians visible");

    let h = 1e-6;
    let mut checked = 0;
    let mut worst = 0f64;
    let mut moved = 0;
    // Each parameter of each Gaussian: central differences.
    for i in 0..params.len() {
        let n_sh = grad::SH_STORED.min(((sh_degree + 1) * (sh_degree + 1)) as usize);
        let mut slots: Vec<(&str, usize)> = (0..3).map(|a| ("mean", a)).chain((0..3).map(|a| ("scale", a))).chain((0..4).map(|a| ("quat", a))).collect();
        slots.push(("opacity", 0));
        slots.extend((0..n_sh * 3).map(|a| ("sh", a)));
        for (kind, a) in slots {
            fn get<'p>(p: &'p mut GaussianParams<f64>, kind: &str, i: usize, a: usize) -> &'p mut f64 {
                match kind {
                    "mean" => &mut p.means[i][a],
                    "scale" => &mut p.log_scales[i][a],
                    "quat" => &mut p.quats[i][a],
                    "opacity" => &mut p.opacity_logits[i],
                    _ => &mut p.sh[i * SH_STORED + a / 3][a % 3],
                }
            }
            let analytic = match kind {
                "mean" => g.params.means[i][a],
                "scale" => g.params.log_scales[i][a],
                "quat" => g.params.quats[i][a],
                "opacity" => g.params.opacity_logits[i],
                _ => g.params.sh[i * SH_STORED + a / 3][a % 3],
            };
            let mut plus = params.clone();
            *get(&mut plus, kind, i, a) += h;
            let mut minus = params.clone();
            *get(&mut minus, kind, i, a) -= h;
            let fp = grad::forward(&plus, &cam, &settings);
            let fm = grad::forward(&minus, &cam, &settings);
            // The tile sets, culling and pixel spans are piecewise constant: only compare
            // where the perturbation left the discrete structure alone.
            if fp.intersections() != fwd.intersections()
                || fm.intersections() != fwd.intersections()
                || fp.splats.len() != visible
                || fm.splats.len() != visible
            {
                continue;
            }
            let numeric = (loss(&fp, &w_rgb, &w_a) - loss(&fm, &w_rgb, &w_a)) / (2.0 * h);
            let err = (numeric - analytic).abs() / (1e-3 + numeric.abs().max(analytic.abs()));
            worst = worst.max(err);
            checked += 1;
            moved += (analytic.abs() > 1e-3) as usize;
            assert!(
                err < 2e-3,
                "seed {seed} (opaque {opaque}, SH {sh_degree}): d/d {kind}[{a}] of Gaussian {i}: analytic {analytic:.6e} vs numeric {numeric:.6e}"
            );
        }
    }
    eprintln!("seed {seed} opaque {opaque} sh {sh_degree}: {checked} derivatives checked ({moved} non-trivial), worst rel err {worst:.2e}");
    assert!(moved > 50, "too few non-trivial derivatives ({moved})");
}

#[test]
fn finite_differences_translucent_sh0() {
    fd_check(1, false, 0);
}

#[test]
fn finite_differences_translucent_sh1() {
    fd_check(2, false, 1);
}

#[test]
fn finite_differences_opaque_sh2() {
    fd_check(3, true, 2);
}

#[test]
fn finite_differences_opaque_sh3() {
    fd_check(4, true, 3);
}

/// The differentiated forward is the product's forward: same RGB and alpha.
#[test]
fn forward_equals_the_product_render() {
    let scene = anygs2mesh::synth::sample_scene().splats(&Default::default());
    let (lo, hi) = scene.robust_bounds(0.0);
    let cam = anygs2mesh::camera::orbit_cameras(lo, hi, &anygs2mesh::camera::OrbitSpec { count: 3, width: 96, height: 80, ..Default::default() });
    let params = GaussianParams::<f32>::from_scene(&scene);
    let settings = GradSettings { sh_degree: scene.sh_degree, ..Default::default() };
    for c in &cam {
        let a = render(&scene, c, &settings.render);
        let b = grad::forward(&params, c, &settings);
        let worst_rgb = a.rgb.iter().zip(&b.rgb).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        let worst_a = a.alpha.iter().zip(&b.alpha).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        assert!(worst_rgb < 1e-4 && worst_a < 1e-4, "{}: rgb {worst_rgb}, alpha {worst_a}", c.name);
        assert!(b.alpha.iter().filter(|&&v| v > 0.5).count() > 500);
    }
}

/// Gradients are bit-identical for 1 and 2 threads.
#[test]
fn backward_is_deterministic_across_thread_counts() {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
    let p64 = random_params(&mut rng, 300, false);
    let params = GaussianParams::<f32> {
        means: p64.means.iter().map(|v| v.map(|x| x as f32)).collect(),
        log_scales: p64.log_scales.iter().map(|v| v.map(|x| x as f32)).collect(),
        quats: p64.quats.iter().map(|v| v.map(|x| x as f32)).collect(),
        opacity_logits: p64.opacity_logits.iter().map(|&x| x as f32).collect(),
        sh: p64.sh.iter().map(|v| v.map(|x| x as f32)).collect(),
    };
    let cam = Camera::from_cam_to_world("det".into(), 120, 100, [100.0, 100.0, 60.0, 50.0], Mat3::IDENTITY, Vec3::new(0.0, 0.0, -2.0));
    let settings = GradSettings::default();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| {
            let fwd = grad::forward(&params, &cam, &settings);
            let v: Vec<f32> = fwd.rgb.iter().map(|x| x - 0.3).collect();
            grad::backward(&params, &fwd, &v, None)
        })
    };
    let (a, b) = (run(1), run(2));
    assert!(a.params == b.params && a.mean2d == b.mean2d, "gradients differ between 1 and 2 threads");
    assert!(a.params.means.iter().flatten().any(|&v| v != 0.0));
}
