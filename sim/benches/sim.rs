//! Sensor and world benchmarks (figures in docs/benchmarks.md).
//!
//! `cargo bench -p sim --bench sim`

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use sim::camera::{Intrinsics, render};
use sim::frames::{mount_to_agent, optical_to_body};
use sim::ground_truth::vehicle_boxes_in_agent_frame;
use sim::lidar::Lidar;
use sim::raycast::Scene;
use sim::rng::{Stream, stream_rng};
use sim::{Scenario, World};
use std::hint::black_box;
use std::path::Path;

/// dair_like with a 64-beam x 1024-step vehicle LiDAR and exactly 150 objects
/// (buildings, traffic, roadside) in the scene at frame 10.
fn scenario() -> Scenario {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml");
    let sets = [
        "agents[0].lidar.beams=64",
        "agents[0].lidar.azimuth_steps=1024",
        "agents[0].lidar.vertical_fov_deg=[-25.0, 3.0]",
        "world.traffic_density=18.0",
    ]
    .map(String::from);
    sim::scenario::load(&file, &sets).expect("bench scenario")
}

fn benches(c: &mut Criterion) {
    let s = scenario();
    let world = World::new(&s);
    let wf = world.frame(10);
    let scene = Scene::new(&wf.objects);
    let ego = s.ego_index();
    let spec = s.agents[ego].lidar.clone().unwrap();
    let lidar = Lidar::new(&spec);
    let sensor_to_world = wf.agent_poses[ego] * mount_to_agent(&spec.mount);
    let own = wf.agent_body(ego).map(|o| o.id);
    eprintln!(
        "scene: {} objects; scan: {} beams x {} steps",
        wf.objects.len(),
        spec.beams,
        spec.azimuth_steps
    );

    let mut g = c.benchmark_group("lidar_64x1024");
    g.sample_size(20);
    g.bench_function("grid_index", |b| {
        b.iter(|| {
            let mut rng = stream_rng(
                1,
                Stream::SensorNoise {
                    agent: 0,
                    sensor: 0,
                    frame: 10,
                },
            );
            black_box(lidar.scan(&scene, &wf.objects, world.roads(), &sensor_to_world, own, &mut rng))
        })
    });
    // Same rays, every box tested: the reference the index must beat.
    let origin = sensor_to_world.translation.vector;
    let rot = sensor_to_world.rotation.to_rotation_matrix();
    let dirs: Vec<Vector3<f64>> = lidar
        .elevations()
        .iter()
        .flat_map(|&el| {
            lidar
                .azimuths()
                .iter()
                .map(move |&az| Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()))
        })
        .map(|d| rot * d)
        .collect();
    g.bench_function("brute_force_rays_only", |b| {
        b.iter(|| {
            dirs.iter()
                .filter(|d| scene.cast_brute_force(&origin, d, spec.max_range_m, own).is_some())
                .count()
        })
    });
    g.bench_function("grid_index_rays_only", |b| {
        let mut caster = scene.caster();
        b.iter(|| {
            dirs.iter()
                .filter(|d| caster.cast(&origin, d, spec.max_range_m, own).is_some())
                .count()
        })
    });
    g.finish();

    let cam = &s.agents[ego].cameras[0];
    let intr = Intrinsics::from_hfov(320, 240, cam.hfov_deg);
    let optical_to_world = wf.agent_poses[ego] * mount_to_agent(&cam.mount) * optical_to_body();
    let mut g = c.benchmark_group("camera");
    g.sample_size(20);
    g.bench_function("render_320x240", |b| {
        b.iter(|| {
            black_box(render(
                &scene,
                &wf.objects,
                world.roads(),
                &intr,
                &optical_to_world,
                own,
            ))
        })
    });
    // The shipped dair_like traffic (denser than the 150-object scene).
    let shipped = sim::scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/dair_like.toml"),
        &[],
    )
    .unwrap();
    let shipped_world = World::new(&shipped);
    let swf = shipped_world.frame(10);
    let sscene = Scene::new(&swf.objects);
    let s_opt = swf.agent_poses[ego] * mount_to_agent(&cam.mount) * optical_to_body();
    eprintln!("shipped dair_like scene: {} objects", swf.objects.len());
    g.bench_function("render_320x240_shipped_dair_like", |b| {
        b.iter(|| black_box(render(&sscene, &swf.objects, shipped_world.roads(), &intr, &s_opt, own)))
    });
    g.finish();

    let mut g = c.benchmark_group("world");
    g.bench_function("frame_plus_ground_truth", |b| {
        let mut f = 0;
        b.iter(|| {
            f = (f + 1) % s.world.frames;
            let wf = world.frame(f);
            let boxes: usize = (0..s.agents.len())
                .map(|a| vehicle_boxes_in_agent_frame(&wf, a).len())
                .sum();
            black_box((wf, boxes))
        })
    });
    g.bench_function("scene_index_build", |b| b.iter(|| black_box(Scene::new(&wf.objects))));
    g.sample_size(20);
    g.bench_function("world_new_from_seed", |b| b.iter(|| black_box(World::new(&s))));
    g.finish();
}

criterion_group!(sim_benches, benches);
criterion_main!(sim_benches);
