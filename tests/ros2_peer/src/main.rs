//! An independent ROS 2 node on the other end of `vgm agent --source ros2`: hiroz (ZettaScale's Rust
//! ROS 2 over Zenoh, its own rmw_zenoh protocol code), configured as rmw_zenoh's default session (a
//! peer listening on localhost only, connected to the robot's router).
//!
//! It does what a robot and a Nav2 bring-up do to a localizer, and writes what it saw as JSON:
//! publishes its camera's mount on a latched `/tf_static`; finds the agent's node and endpoints in the ROS graph; brings it up through its lifecycle
//! services (`--managed`) and reads its state; lists, gets and sets its parameters (also refused
//! sets); reads the latched `/map`; sends an `initialpose` hint; plays a rendered sequence
//! (CameraInfo, Image, Odometry, and `/clock` with `--sim-time`) in real time while it records
//! `amcl_pose` and `/tf`; subscribes to `amcl_pose` late; calls `reinitialize_global_localization`
//! and `request_nomotion_update` and watches `particlecloud` while the agent searches again; and
//! deactivates it. `tests/ros2_peer/interop.py` starts everything and judges the JSON.
//!
//! Usage: vgm-ros2-peer --router tcp/127.0.0.1:PORT --sequence DIR --out FILE [--namespace /robot_7]
//!        [--node vgm_localization] [--managed] [--sim-time]

use std::{
    collections::BTreeMap,
    fs,
    num::NonZeroUsize,
    path::PathBuf,
    sync::{Arc, Mutex},
    thread,
    time::{Duration, Instant, SystemTime, UNIX_EPOCH},
};

use hiroz::{
    Builder,
    context::ZContextBuilder,
    parameter::{Parameter, ParameterClient, ParameterTarget, ParameterValue},
    qos::{QosDurability, QosHistory, QosProfile},
};
use hiroz_msgs::{
    builtin_interfaces::Time,
    lifecycle_msgs::{
        ChangeStateRequest, GetStateRequest, Transition,
        srv::{ChangeState, GetState},
    },
    geometry_msgs::{
        Point, Pose, PoseArray, PoseWithCovariance, PoseWithCovarianceStamped, Quaternion, Transform,
        TransformStamped, Twist, TwistWithCovariance, Vector3,
    },
    nav_msgs::{OccupancyGrid, Odometry},
    rosgraph_msgs::Clock,
    sensor_msgs::{CameraInfo, Image},
    std_msgs::Header,
    std_srvs::{EmptyRequest, srv::Empty},
    tf2_msgs::TFMessage,
};
use serde::Deserialize;
use serde_json::{Value, json};

type Shared<T> = Arc<Mutex<Vec<T>>>;

const SIM_START_NS: i64 = 1_000_000_000_000; // the simulator's clock starts at 1000 s
const CALL: Duration = Duration::from_secs(5);

#[derive(Deserialize)]
struct CameraSpec {
    width: u32,
    height: u32,
    k: [f64; 9],
    d: Vec<f64>,
    frame_id: String,
}

#[derive(Deserialize)]
struct FrameSpec {
    t: f64,
    file: String,
}

#[derive(Deserialize)]
struct OdomSpec {
    t: f64,
    x: f64,
    y: f64,
    yaw: f64,
    vx: f64,
    vy: f64,
    omega: f64,
}

#[derive(Deserialize)]
struct MountSpec {
    height: f64,
    yaw: f64,
}

#[derive(Deserialize)]
struct Sequence {
    camera: CameraSpec,
    mount: MountSpec,
    hint: [f64; 3],
    frames: Vec<FrameSpec>,
    odometry: Vec<OdomSpec>,
    hold_s: f64,
}

struct Args {
    router: String,
    sequence: PathBuf,
    out: PathBuf,
    namespace: String,
    node: String,
    managed: bool,
    sim_time: bool,
}

fn parse_args() -> Args {
    let mut args = Args {
        router: String::new(),
        sequence: PathBuf::new(),
        out: PathBuf::new(),
        namespace: "/robot_7".into(),
        node: "vgm_localization".into(),
        managed: false,
        sim_time: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().unwrap_or_else(|| panic!("{flag} needs a value"));
        match flag.as_str() {
            "--router" => args.router = value(),
            "--sequence" => args.sequence = value().into(),
            "--out" => args.out = value().into(),
            "--namespace" => args.namespace = value(),
            "--node" => args.node = value(),
            "--managed" => args.managed = true,
            "--sim-time" => args.sim_time = true,
            other => panic!("unknown argument {other}"),
        }
    }
    assert!(!args.router.is_empty(), "--router ENDPOINT is required");
    args
}

/// Time as the robot stamps it: this machine's, or the simulator's (`/clock`) with `--sim-time`.
#[derive(Clone, Copy)]
struct Clocks {
    began: Instant,
    sim: bool,
}

impl Clocks {
    fn now_ns(&self) -> i64 {
        if self.sim {
            SIM_START_NS + self.began.elapsed().as_nanos() as i64
        } else {
            SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as i64
        }
    }
}

fn stamp(ns: i64) -> Time {
    Time { sec: (ns / 1_000_000_000) as i32, nanosec: (ns % 1_000_000_000) as u32 }
}

fn ns_of(time: &Time) -> i64 {
    time.sec as i64 * 1_000_000_000 + time.nanosec as i64
}

fn header(ns: i64, frame_id: &str) -> Header {
    Header { stamp: stamp(ns), frame_id: frame_id.into() }
}

fn planar_pose(x: f64, y: f64, yaw: f64) -> Pose {
    Pose {
        position: Point { x, y, z: 0.0 },
        orientation: Quaternion { x: 0.0, y: 0.0, z: (yaw / 2.0).sin(), w: (yaw / 2.0).cos() },
    }
}

/// The quaternion of roll, pitch, yaw (ROS's fixed-axis RPY, as URDF writes them).
fn rpy(roll: f64, pitch: f64, yaw: f64) -> Quaternion {
    let (sr, cr) = (roll / 2.0).sin_cos();
    let (sp, cp) = (pitch / 2.0).sin_cos();
    let (sy, cy) = (yaw / 2.0).sin_cos();
    Quaternion {
        x: sr * cp * cy - cr * sp * sy,
        y: cr * sp * cy + sr * cp * sy,
        z: cr * cp * sy - sr * sp * cy,
        w: cr * cp * cy + sr * sp * sy,
    }
}

fn yaw_of(q: &Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

fn latched(depth: usize) -> QosProfile {
    QosProfile {
        durability: QosDurability::TransientLocal,
        history: QosHistory::KeepLast(NonZeroUsize::new(depth).unwrap()),
        ..Default::default()
    }
}

fn keep_last(depth: usize) -> QosProfile {
    QosProfile { history: QosHistory::KeepLast(NonZeroUsize::new(depth).unwrap()), ..Default::default() }
}

fn wait_until(seconds: f64, mut done: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    while Instant::now() < deadline {
        if done() {
            return true;
        }
        thread::sleep(Duration::from_millis(50));
    }
    done()
}

/// `pkg::msg::dds_::Type_` (what the graph's tokens carry) as `ros2 topic list -t` prints it: `pkg/msg/Type`.
fn ros_type(dds: &str) -> String {
    let parts: Vec<&str> = dds.split("::").collect();
    match parts.as_slice() {
        [package, kind, "dds_", name] => format!("{package}/{kind}/{}", name.trim_end_matches('_')),
        _ => dds.to_string(),
    }
}

fn value_json(value: &ParameterValue) -> Value {
    match value {
        ParameterValue::Bool(b) => json!(b),
        ParameterValue::Integer(i) => json!(i),
        ParameterValue::Double(d) => json!(d),
        ParameterValue::String(s) => json!(s),
        other => json!(format!("{other:?}")),
    }
}

fn main() -> hiroz::Result<()> {
    let args = parse_args();
    let sequence: Sequence = serde_json::from_slice(&fs::read(args.sequence.join("sequence.json"))?)
        .map_err(|e| format!("sequence.json: {e}"))?;
    let rt = tokio::runtime::Runtime::new()?;
    let mut report: BTreeMap<&str, Value> = BTreeMap::new();

    // rmw_zenoh's default session: a peer that listens on localhost only and knows its router.
    let ctx = ZContextBuilder::default()
        .with_domain_id(0)
        .with_mode("peer")
        .with_listen_endpoints(["tcp/127.0.0.1:0"])
        .with_connect_endpoints([args.router.as_str()])
        .build()?;
    let node = Arc::new(ctx.create_node("robot_driver").with_namespace(&args.namespace).build()?);
    let clocks = Clocks { began: Instant::now(), sim: args.sim_time };

    // What the robot listens to, made before the agent is up: latched topics must reach it anyway.
    let poses: Shared<(i64, f64, f64, f64, f64)> = Arc::default();
    let transforms: Shared<Value> = Arc::default();
    let maps: Shared<Value> = Arc::default();
    let clouds: Shared<usize> = Arc::default();
    let _pose_sub = {
        let poses = poses.clone();
        node.create_sub::<PoseWithCovarianceStamped>("amcl_pose")
            .with_qos(latched(1))
            .build_with_callback(move |m: PoseWithCovarianceStamped| {
                let p = &m.pose.pose;
                poses.lock().unwrap().push((ns_of(&m.header.stamp), p.position.x, p.position.y,
                                            yaw_of(&p.orientation), m.pose.covariance[0]));
            })?
    };
    let _tf_sub = {
        let transforms = transforms.clone();
        node.create_sub::<TFMessage>("/tf").with_qos(keep_last(100)).build_with_callback(move |m: TFMessage| {
            for t in &m.transforms {
                transforms.lock().unwrap().push(json!({
                    "stamp_ns": ns_of(&t.header.stamp), "parent": t.header.frame_id, "child": t.child_frame_id,
                    "x": t.transform.translation.x, "y": t.transform.translation.y,
                    "yaw": yaw_of(&t.transform.rotation)}));
            }
        })?
    };
    let _map_sub = {
        let maps = maps.clone();
        node.create_sub::<OccupancyGrid>("/map").with_qos(latched(1)).build_with_callback(move |m: OccupancyGrid| {
            let free = m.data.iter().filter(|&&v| v == 0).count();
            let occupied = m.data.iter().filter(|&&v| v == 100).count();
            maps.lock().unwrap().push(json!({
                "frame_id": m.header.frame_id, "stamp_ns": ns_of(&m.header.stamp), "width": m.info.width,
                "height": m.info.height, "resolution": m.info.resolution, "origin_x": m.info.origin.position.x,
                "origin_y": m.info.origin.position.y, "cells": m.data.len(), "free": free, "occupied": occupied}));
        })?
    };
    let _cloud_sub = {
        let clouds = clouds.clone();
        node.create_sub::<PoseArray>("particlecloud").build_with_callback(move |m: PoseArray| {
            clouds.lock().unwrap().push(m.poses.len());
        })?
    };
    let odom_pub = node.create_pub::<Odometry>("odom").with_qos(keep_last(50)).build()?;
    let image_pub = node.create_pub::<Image>("camera/image_raw").with_qos(keep_last(5)).build()?;
    let info_pub = node.create_pub::<CameraInfo>("camera/camera_info").with_qos(keep_last(5)).build()?;
    let hint_pub = node.create_pub::<PoseWithCovarianceStamped>("initialpose").build()?;

    // robot_state_publisher's fixed frames, latched, sent before anyone listens: base_footprint ->
    // camera_link (the mount) -> camera_optical_frame (REP-103's optical rotation).
    let static_pub = node.create_pub::<TFMessage>("/tf_static").with_qos(latched(1)).build()?;
    let link = |parent: &str, child: &str, z: f64, rotation: Quaternion| TransformStamped {
        header: header(clocks.now_ns(), parent), child_frame_id: child.into(),
        transform: Transform { translation: Vector3 { x: 0.0, y: 0.0, z }, rotation },
    };
    let half_pi = std::f64::consts::FRAC_PI_2;
    static_pub.publish(&TFMessage { transforms: vec![
        link("base_footprint", "camera_link", sequence.mount.height, rpy(0.0, 0.0, sequence.mount.yaw)),
        link("camera_link", &sequence.camera.frame_id, 0.0, rpy(-half_pi, 0.0, -half_pi)),
    ] })?;

    // /clock, as a simulator runs it: 100 Hz from the start.
    let clock_thread = args.sim_time.then(|| {
        let clock_pub = node.create_pub::<Clock>("/clock").with_qos(keep_last(1)).build().expect("/clock");
        thread::spawn(move || loop {
            if clock_pub.publish(&Clock { clock: stamp(clocks.now_ns()) }).is_err() {
                return;
            }
            thread::sleep(Duration::from_millis(10));
        })
    });

    // 1. The graph: the agent's node and its endpoints, as `ros2 node info` lists them.
    let graph = ctx.graph().clone();
    let ns = args.namespace.clone();
    let agent_seen = wait_until(120.0, || {
        graph.get_node_names().iter().any(|(name, namespace)| name == &args.node && namespace == &ns)
    });
    report.insert("agent_in_graph", json!(agent_seen));
    eprintln!("[peer] agent in the graph: {agent_seen} ({:?})", graph.get_node_names());
    let topics = |want: &str| -> Vec<String> {
        graph.get_topic_names_and_types().into_iter().filter(|(t, _)| t.starts_with(want)).map(|(t, ty)| format!("{t} {}", ros_type(&ty))).collect()
    };
    // Its services, once discovery has settled: the count of the agent's stops growing for a second.
    let agent_services = || graph.get_service_names_and_types().iter()
        .filter(|(s, _)| s.starts_with(&ns) && !s.starts_with(&format!("{ns}/robot_driver/"))).count();
    let (mut seen, mut steady) = (0, Instant::now());
    wait_until(30.0, || {
        let now = agent_services();
        if now != seen {
            (seen, steady) = (now, Instant::now());
        }
        seen > 0 && steady.elapsed() > Duration::from_secs(1)
    });
    report.insert("nodes", json!(graph.get_node_names()));
    report.insert("topics", json!(topics("/")));
    report.insert("services", json!(graph.get_service_names_and_types()
        .into_iter().filter(|(s, _)| s.starts_with(&ns)).map(|(s, ty)| format!("{s} {}", ros_type(&ty))).collect::<Vec<_>>()));

    eprintln!("[peer] services: {:?}", graph.get_service_names_and_types());
    // 2. The lifecycle, as Nav2's lifecycle manager drives it. (hiroz's own ZLifecycleClient keys its calls
    // with service hashes that are not Jazzy's, so a real rmw_zenoh lifecycle node would not answer it
    // either; these clients use hiroz-msgs' generated types, whose hashes are.)
    let get_state = node.create_client::<GetState>(&format!("{}/get_state", args.node)).build()?;
    let change_state = node.create_client::<ChangeState>(&format!("{}/change_state", args.node)).build()?;
    let state = || -> hiroz::Result<String> {
        Ok(rt.block_on(get_state.call_with_timeout(&GetStateRequest {}, CALL))?.current_state.label)
    };
    let change = |id: u8, label: &str| -> hiroz::Result<String> {
        let request = ChangeStateRequest { transition: Transition { id, label: String::new() } };
        Ok(format!("{label} {}", rt.block_on(change_state.call_with_timeout(&request, CALL))?.success))
    };
    thread::sleep(Duration::from_millis(300));
    let mut states = vec![state()?];
    if args.managed {
        states.extend([change(1, "configure")?, state()?, change(3, "activate")?, state()?]);
    }
    report.insert("lifecycle", json!(states));

    // 3. Parameters, as `ros2 param` calls them.
    let target = ParameterTarget::from_fqn(&format!("{}/{}", args.namespace, args.node)).expect("node name");
    let params = ParameterClient::new(node.clone(), target)?;
    let parameters = rt.block_on(async {
        let timeout = |what: &'static str| move |_| -> Box<dyn std::error::Error + Send + Sync> { format!("{what} timed out").into() };
        let listed = tokio::time::timeout(CALL, params.list(&[] as &[&str], None)).await
            .map_err(timeout("list_parameters"))??;
        let names = ["transform_tolerance", "use_sim_time", "global_frame_id", "tf_broadcast"];
        let before = tokio::time::timeout(CALL, params.get(&names)).await.map_err(timeout("get_parameters"))??;
        let set = |name: &str, value| Parameter::new(name, value);
        let results = tokio::time::timeout(CALL, params.set(&[
            set("transform_tolerance", ParameterValue::Double(0.15)),
            set("transform_tolerance", ParameterValue::Double(99.0)),
            set("use_sim_time", ParameterValue::Bool(!args.sim_time)),
            set("no_such_parameter", ParameterValue::Bool(true))])).await.map_err(timeout("set_parameters"))??;
        let after = tokio::time::timeout(CALL, params.get(&["transform_tolerance", "use_sim_time"])).await
            .map_err(timeout("get_parameters"))??;
        hiroz::Result::Ok(json!({
            "names": listed.names,
            "before": names.iter().zip(&before).map(|(n, v)| (n.to_string(), value_json(v))).collect::<BTreeMap<_, _>>(),
            "set": results.iter().map(|r| json!({"successful": r.successful, "reason": r.reason})).collect::<Vec<_>>(),
            "after": after.iter().map(value_json).collect::<Vec<_>>(),
        }))
    })?;
    report.insert("parameters", parameters);

    // 4. The latched map: it may have come before anything else.
    wait_until(10.0, || !maps.lock().unwrap().is_empty());
    report.insert("maps", json!(maps.lock().unwrap().clone()));

    // 5. A hint (RViz's 2D Pose Estimate), again until the agent answers with a pose.
    let [hx, hy, hyaw] = sequence.hint;
    let mut hinted = false;
    for _ in 0..40 {
        let mut covariance = [0.0; 36];
        (covariance[0], covariance[7], covariance[35]) = (0.25, 0.25, 0.07);
        hint_pub.publish(&PoseWithCovarianceStamped {
            header: header(clocks.now_ns(), "map"),
            pose: PoseWithCovariance { pose: planar_pose(hx, hy, hyaw), covariance },
        })?;
        if wait_until(0.5, || !poses.lock().unwrap().is_empty()) {
            hinted = true;
            break;
        }
    }
    report.insert("hint_answered", json!(hinted));

    // 6. The sequence in real time: each frame with its CameraInfo, odometry at its rate.
    let camera = &sequence.camera;
    let mut p = [0.0; 12];
    (p[0], p[2], p[5], p[6], p[10]) = (camera.k[0], camera.k[2], camera.k[4], camera.k[5], 1.0);
    let info = |ns: i64| CameraInfo {
        header: header(ns, &camera.frame_id), width: camera.width, height: camera.height,
        distortion_model: "plumb_bob".into(), d: camera.d.clone(), k: camera.k,
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], p, ..Default::default()
    };
    let images: Vec<Vec<u8>> = sequence.frames.iter().map(|f| fs::read(args.sequence.join(&f.file)))
        .collect::<std::io::Result<_>>()?;
    let play_from = Instant::now();
    let t0_ns = clocks.now_ns();
    let (mut next_frame, mut next_odom) = (0, 0);
    let at = |t: f64| t0_ns + (t * 1e9) as i64;
    while next_frame < sequence.frames.len() || next_odom < sequence.odometry.len() {
        let elapsed = play_from.elapsed().as_secs_f64();
        while next_odom < sequence.odometry.len() && sequence.odometry[next_odom].t <= elapsed {
            let o = &sequence.odometry[next_odom];
            odom_pub.publish(&Odometry {
                header: header(at(o.t), "odom"), child_frame_id: "base_link".into(),
                pose: PoseWithCovariance { pose: planar_pose(o.x, o.y, o.yaw), covariance: [0.0; 36] },
                twist: TwistWithCovariance {
                    twist: Twist { linear: Vector3 { x: o.vx, y: o.vy, z: 0.0 }, angular: Vector3 { x: 0.0, y: 0.0, z: o.omega } },
                    covariance: [0.0; 36],
                },
            })?;
            next_odom += 1;
        }
        if next_frame < sequence.frames.len() && sequence.frames[next_frame].t <= elapsed {
            let ns = at(sequence.frames[next_frame].t);
            info_pub.publish(&info(ns))?;
            image_pub.publish(&Image {
                header: header(ns, &camera.frame_id), height: camera.height, width: camera.width,
                encoding: "mono8".into(), is_bigendian: 0, step: camera.width,
                data: images[next_frame].clone().into(),
            })?;
            next_frame += 1;
        }
        thread::sleep(Duration::from_millis(2));
    }
    thread::sleep(Duration::from_secs_f64(sequence.hold_s));
    report.insert("t0_ns", json!(t0_ns));
    report.insert("frames_sent", json!(sequence.frames.len()));
    report.insert("odometry_sent", json!(sequence.odometry.len()));
    report.insert("poses", json!(poses.lock().unwrap().iter()
        .map(|&(ns, x, y, yaw, var)| json!([ns, x, y, yaw, var])).collect::<Vec<_>>()));
    report.insert("transforms", json!(transforms.lock().unwrap().clone()));

    // 7. A late subscription (RViz opened now) gets the latched pose at once.
    let late: Shared<i64> = Arc::default();
    let _late_sub = {
        let late = late.clone();
        node.create_sub::<PoseWithCovarianceStamped>("amcl_pose").with_qos(latched(1))
            .build_with_callback(move |m: PoseWithCovarianceStamped| late.lock().unwrap().push(ns_of(&m.header.stamp)))?
    };
    let late_got = wait_until(5.0, || !late.lock().unwrap().is_empty());
    report.insert("late_pose", json!(late_got));

    // 8. AMCL's services: a global search from scratch, and an update without motion. The robot stands
    // still meanwhile (the last frame and zero odometry) and the hypotheses come out.
    let reinitialize = node.create_client::<Empty>("reinitialize_global_localization").build()?;
    let nomotion = node.create_client::<Empty>("request_nomotion_update").build()?;
    let poses_before = poses.lock().unwrap().len();
    let called = Instant::now();
    let reinit_ok = rt.block_on(reinitialize.call_with_timeout(&EmptyRequest {}, CALL)).is_ok();
    report.insert("reinitialize", json!({"ok": reinit_ok, "ms": called.elapsed().as_secs_f64() * 1e3}));
    let called = Instant::now();
    let nomotion_ok = rt.block_on(nomotion.call_with_timeout(&EmptyRequest {}, CALL)).is_ok();
    report.insert("request_nomotion_update", json!({"ok": nomotion_ok, "ms": called.elapsed().as_secs_f64() * 1e3}));
    let last = sequence.odometry.last().expect("odometry");
    let still_until = Instant::now() + Duration::from_secs(20);
    let mut tick = 0;
    while Instant::now() < still_until && !clouds.lock().unwrap().iter().any(|&n| n > 0) {
        let ns = clocks.now_ns();
        odom_pub.publish(&Odometry {
            header: header(ns, "odom"), child_frame_id: "base_link".into(),
            pose: PoseWithCovariance { pose: planar_pose(last.x, last.y, last.yaw), covariance: [0.0; 36] },
            ..Default::default()
        })?;
        if tick % 25 == 0 {
            info_pub.publish(&info(ns))?;
            image_pub.publish(&Image {
                header: header(ns, &camera.frame_id), height: camera.height, width: camera.width,
                encoding: "mono8".into(), is_bigendian: 0, step: camera.width,
                data: images.last().unwrap().clone().into(),
            })?;
        }
        tick += 1;
        thread::sleep(Duration::from_millis(20));
    }
    report.insert("particlecloud", json!(clouds.lock().unwrap().clone()));
    let poses_after = poses.lock().unwrap().len();
    report.insert("poses_while_searching", json!(poses_after - poses_before));

    // 9. Deactivated (a managed node), it falls silent.
    if args.managed {
        let mut states = vec![change(4, "deactivate")?, state()?];
        thread::sleep(Duration::from_millis(300));
        let count = poses.lock().unwrap().len();
        thread::sleep(Duration::from_secs(1));
        states.push(format!("poses in the second after: {}", poses.lock().unwrap().len() - count));
        report.insert("deactivated", json!(states));
    }
    report.insert("sim_time", json!(args.sim_time));
    fs::write(&args.out, serde_json::to_vec_pretty(&report).map_err(|e| e.to_string())?)?;
    drop(clock_thread);
    Ok(())
}
