//! The renderer on whatever adapter this machine has (Mesa's lavapipe in CI): a frame of a fixed seed shows the
//! kitchen's objects where their geometry is, is the same on every run, and changes when only the visual seed
//! changes while the simulated state stays bit-identical.

use cacti_sim::render::{FrameRequest, RenderConfig, Renderer, VisualParams, default_cameras};
use cacti_sim::scene::{Material, SceneDescription};
use cacti_sim::{Env, EnvConfig, Task};

fn renderer() -> Renderer {
    Renderer::new(RenderConfig {
        width: 96,
        height: 96,
        cameras: default_cameras(),
        batch: 8,
    })
    .expect("a graphics adapter (CI installs mesa-vulkan-drivers)")
}

fn scene(task: Task) -> SceneDescription {
    Env::new(task, 3, 5, EnvConfig::default()).scene()
}

#[test]
fn frames_are_stable_and_show_the_objects() {
    let mut r = renderer();
    let s = scene(Task::ALL[0]);
    let v = VisualParams::canonical();
    let reqs = [
        FrameRequest {
            scene: &s,
            visual: &v,
            camera: 0,
        },
        FrameRequest {
            scene: &s,
            visual: &v,
            camera: 1,
        },
    ];
    let a = r.render(&reqs).unwrap();
    let b = renderer().render(&reqs).unwrap();
    assert_eq!(a.len(), 2 * 96 * 96 * 3);
    assert_eq!(a, b, "the same scene and look render the same pixels");
    assert_ne!(
        a[..96 * 96 * 3],
        a[96 * 96 * 3..],
        "the two cameras see different views"
    );
    // the image is not one flat colour: geometry is drawn, lit and textured
    let distinct: std::collections::HashSet<&[u8]> = a[..96 * 96 * 3].chunks(3).collect();
    assert!(
        distinct.len() > 200,
        "only {} distinct colours",
        distinct.len()
    );
    // colour regions follow the geometry: paint the kettle and the microwave pure red and see red pixels appear
    // exactly where they are
    let target = |m: &Material| matches!(m, Material::Kettle(_) | Material::Microwave(_));
    let mut red = VisualParams::canonical();
    for v in 0..3u8 {
        for m in [Material::Kettle(v), Material::Microwave(v)] {
            red.surfaces[m.id() as usize].color = [1.0, 0.0, 0.0];
            red.surfaces[m.id() as usize].specular = 0.0;
        }
    }
    assert!(s.parts.iter().any(|p| target(&p.material)));
    let mut without = s.clone();
    without.parts.retain(|p| !target(&p.material));
    let both = |scene| {
        [
            FrameRequest {
                scene,
                visual: &red,
                camera: 0,
            },
            FrameRequest {
                scene,
                visual: &red,
                camera: 1,
            },
        ]
    };
    let with_kettle = r.render(&both(&s)).unwrap();
    let no_kettle = r.render(&both(&without)).unwrap();
    let changed = with_kettle
        .chunks(3)
        .zip(no_kettle.chunks(3))
        .filter(|(x, y)| x != y)
        .count();
    let reddish = with_kettle
        .chunks(3)
        .zip(no_kettle.chunks(3))
        .filter(|(x, y)| x != y && x[0] > 2 * x[1].max(x[2]).max(10))
        .count();
    assert!(changed > 10, "the kettle covers {changed} pixels");
    assert!(
        reddish * 2 > changed,
        "the kettle's pixels are red: {reddish} of {changed}"
    );
}

#[test]
fn visual_seeds_change_pixels_not_state() {
    let task = Task::ALL[3];
    let env = Env::new(task, 7, 11, EnvConfig::default());
    let before = env.observation();
    let s = env.scene();
    let mut r = renderer();
    let (v1, v2) = (VisualParams::random(1), VisualParams::random(2));
    let f1 = r
        .render(&[FrameRequest {
            scene: &s,
            visual: &v1,
            camera: 0,
        }])
        .unwrap();
    let f2 = r
        .render(&[FrameRequest {
            scene: &s,
            visual: &v2,
            camera: 0,
        }])
        .unwrap();
    assert_ne!(f1, f2, "another visual seed looks different");
    let f1b = r
        .render(&[FrameRequest {
            scene: &s,
            visual: &VisualParams::random(1),
            camera: 0,
        }])
        .unwrap();
    assert_eq!(f1, f1b, "the same visual seed looks the same");
    let after = env.observation();
    assert_eq!(
        before.map(f64::to_bits),
        after.map(f64::to_bits),
        "rendering does not touch the simulation"
    );
    assert_eq!(env.scene(), s);
}

#[test]
fn bad_configurations_are_refused() {
    let bad = |w, h, cams: Vec<_>| {
        Renderer::new(RenderConfig {
            width: w,
            height: h,
            cameras: cams,
            batch: 4,
        })
        .err()
        .map(|e| e.to_string())
    };
    assert!(
        bad(0, 64, default_cameras())
            .unwrap()
            .contains("resolution")
    );
    assert!(bad(64, 64, vec![]).unwrap().contains("camera"));
    let mut r = renderer();
    let s = scene(Task::ALL[0]);
    let v = VisualParams::canonical();
    assert!(
        r.render(&[FrameRequest {
            scene: &s,
            visual: &v,
            camera: 5
        }])
        .is_err()
    );
}

/// A frame does not depend on the other frames of its submission (up to edge rounding): the eval job renders every episode of a pair (each
/// with its own look and scene) in one batch, the render job one episode at a time, and both must give the same pixels.
#[test]
fn a_frame_is_the_same_alone_and_in_a_mixed_batch() {
    let mut r = renderer();
    let scenes: Vec<SceneDescription> = (0..3).map(|k| scene(Task::ALL[k * 4])).collect();
    let looks = [
        VisualParams::random(5),
        VisualParams::canonical(),
        VisualParams::random(9),
    ];
    let reqs: Vec<FrameRequest> = (0..3)
        .flat_map(|k| {
            let (scene, visual) = (&scenes[k], &looks[k]);
            (0..2).map(move |camera| FrameRequest {
                scene,
                visual,
                camera,
            })
        })
        .collect();
    let batch = r.render(&reqs).unwrap();
    let fb = 96 * 96 * 3;
    for (i, q) in reqs.iter().enumerate() {
        let alone = r
            .render(&[FrameRequest {
                scene: q.scene,
                visual: q.visual,
                camera: q.camera,
            }])
            .unwrap();
        // the frame's tile sits elsewhere in the atlas: rasterization may round a few edge pixels differently
        let differ = alone
            .iter()
            .zip(&batch[i * fb..(i + 1) * fb])
            .filter(|(a, b)| a.abs_diff(**b) > 8)
            .count();
        assert!(
            differ * 1000 <= fb,
            "frame {i}: {differ} of {fb} bytes differ from the batched frame"
        );
    }
}

/// Pixels of the island's controls (knobs and light switch) in each of a layout's three cameras at 64 x 64: the
/// frames with and without them, where they differ. With `CACTI_DUMP_RIG=DIR`, also writes the frames as PPM there.
#[test]
fn the_island_camera_shows_the_knobs_and_the_switch_many_times_larger_than_the_wall_cameras() {
    use cacti_sim::render::cameras;
    let controls = |m: &Material| matches!(m, Material::Knob | Material::LightSwitch);
    let v = VisualParams::canonical();
    use cacti_sim::layout::Side;
    // two layouts with the island on each side
    let seeds = [Side::Left, Side::Right].into_iter().flat_map(|side| {
        (0..100u64)
            .filter(move |&k| cacti_sim::Layout::from_seed(k).island == side)
            .take(2)
    });
    for seed in seeds {
        let env = Env::new(Task::ALL[0], seed, 5, EnvConfig::default());
        let rig = cameras(env.layout(), 3);
        let mut r = Renderer::new(RenderConfig {
            width: 64,
            height: 64,
            cameras: rig.clone(),
            batch: 8,
        })
        .unwrap();
        let s = env.scene();
        let mut without = s.clone();
        without.parts.retain(|p| !controls(&p.material));
        assert!(without.parts.len() < s.parts.len());
        let reqs = |scene| -> Vec<FrameRequest> {
            (0..3)
                .map(|camera| FrameRequest {
                    scene,
                    visual: &v,
                    camera,
                })
                .collect()
        };
        let (a, b) = (
            r.render(&reqs(&s)).unwrap(),
            r.render(&reqs(&without)).unwrap(),
        );
        let f = 64 * 64 * 3;
        let px: Vec<usize> = (0..3)
            .map(|c| {
                a[c * f..(c + 1) * f]
                    .chunks(3)
                    .zip(b[c * f..(c + 1) * f].chunks(3))
                    .filter(|(x, y)| x != y)
                    .count()
            })
            .collect();
        if let Ok(dir) = std::env::var("CACTI_DUMP_RIG") {
            for c in 0..3 {
                let mut ppm = b"P6\n64 64\n255\n".to_vec();
                ppm.extend_from_slice(&a[c * f..(c + 1) * f]);
                std::fs::write(format!("{dir}/rig-{seed}-{c}.ppm"), ppm).unwrap();
            }
        }
        println!(
            "layout {seed} ({:?} island): control pixels left/right/island {px:?}",
            env.layout().island
        );
        assert!(
            px[2] > 3 * px[0].max(px[1]) && px[2] > 40,
            "layout {seed}: control pixels left/right/island {px:?}"
        );
        // moving the island camera to another layout's rig is a renderer call, not a new renderer
        r.set_cameras(cameras(&cacti_sim::Layout::from_seed(seed + 1), 3))
            .unwrap();
        assert!(r.set_cameras(Vec::new()).is_err());
    }
}
