//! `swarm-agent merge` on cases cut from real maps (fixtures/cases, see its README): placements
//! within tolerance, rejection of maps that do not overlap, and clear errors on bad input.

// Test helpers outside #[test] functions unwrap too: a broken fixture should fail loudly.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

fn case_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/cases")
        .join(name)
}

struct Truth {
    expect: Vec<String>,
    /// map0_from_mapi as (x, y, theta).
    map0_from: Vec<(f64, f64, f64)>,
}

fn truth(dir: &Path) -> Truth {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap()).unwrap();
    let tw: Vec<(f64, f64, f64)> = v["T_world"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            (
                t[0].as_f64().unwrap(),
                t[1].as_f64().unwrap(),
                t[2].as_f64().unwrap(),
            )
        })
        .collect();
    let (x0, y0, a0) = tw[0];
    let map0_from = tw
        .iter()
        .map(|&(x, y, a)| {
            let (dx, dy) = (x - x0, y - y0);
            let th = (a - a0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            (
                a0.cos() * dx + a0.sin() * dy,
                -a0.sin() * dx + a0.cos() * dy,
                th,
            )
        })
        .collect();
    let expect = v["expect"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.as_str().unwrap().to_owned())
        .collect();
    Truth { expect, map0_from }
}

fn run_merge(dir: &Path, out: &Path) -> serde_json::Value {
    let n = std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "yaml")
        })
        .count();
    let maps: Vec<PathBuf> = (0..n).map(|i| dir.join(format!("map_{i}.yaml"))).collect();
    let report = out.join("report.json");
    let status = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
        .arg("merge")
        .arg("--report")
        .arg(&report)
        .arg("--output")
        .arg(out.join("merged.pgm"))
        .args(&maps)
        .status()
        .unwrap();
    assert!(status.success(), "merge failed on {}", dir.display());
    serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap()
}

/// Checks every map of a case: `must` placed within a cell and half a degree, `must_not` not.
fn check_case(name: &str) {
    let dir = case_dir(name);
    let tmp = tempfile::tempdir().unwrap();
    let report = run_merge(&dir, tmp.path());
    let truth = truth(&dir);
    let maps = report["maps"].as_array().unwrap();
    assert_eq!(maps.len(), truth.expect.len());
    assert!(report["elapsed_ms"].as_f64().unwrap() > 0.0);
    for (i, m) in maps.iter().enumerate().skip(1) {
        let merged = m["merged"].as_bool().unwrap();
        match truth.expect[i].as_str() {
            "must" => {
                assert!(merged, "{name}: map {i} not merged: {m}");
                let t = &m["transform"];
                let (x, y, th) = (
                    t["x"].as_f64().unwrap(),
                    t["y"].as_f64().unwrap(),
                    t["theta"].as_f64().unwrap(),
                );
                let (tx, ty, tth) = truth.map0_from[i];
                let dth = (th - tth + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI;
                assert!(
                    dth.abs() < 0.5f64.to_radians(),
                    "{name}: map {i} rotation off by {dth} rad"
                );
                // Translations compared at map i's origin; the rotation check bounds the rest.
                let err_m = ((x - tx).powi(2) + (y - ty).powi(2)).sqrt();
                assert!(err_m < 0.05, "{name}: map {i} off by {err_m} m");
                let c = m["confidence"].as_f64().unwrap();
                assert!(c > 0.0 && c <= 1.0, "{name}: confidence {c}");
            }
            "must_not" => {
                assert!(!merged, "{name}: map {i} is a false merge: {m}");
                assert!(m["transform"].is_null());
            }
            _ => {}
        }
    }
    // The merged map exists, is in map 0's frame and holds map 0's walls.
    let merged = agent::mapfile::load_map(&tmp.path().join("merged.yaml"), &Default::default())
        .unwrap()
        .grid;
    let map0 = agent::mapfile::load_map(&dir.join("map_0.yaml"), &Default::default())
        .unwrap()
        .grid;
    let g = map0.geometry();
    let w = g.width() as usize;
    let walls: Vec<_> = map0
        .cells()
        .iter()
        .enumerate()
        .filter(|(_, v)| **v == 100)
        .map(|(i, _)| g.cell_centre_m((i % w) as i64, (i / w) as i64))
        .collect();
    let kept = walls
        .iter()
        .filter(|p| merged.value_at(**p) == Some(100))
        .count();
    assert!(
        kept as f64 > 0.97 * walls.len() as f64,
        "{name}: merged map keeps {kept} of {} walls of map 0",
        walls.len()
    );
}

#[test]
fn places_a_pair_of_freiburg_submaps() {
    check_case("pair_freiburg");
}

#[test]
fn places_a_pair_of_fhw_submaps() {
    check_case("pair_fhw");
}

#[test]
fn places_a_pair_in_one_lab_room() {
    check_case("pair_hbrs");
}

#[test]
fn swarm_places_overlapping_and_refuses_a_stranger() {
    check_case("swarm_freiburg");
}

#[test]
fn places_a_small_pair_whose_walls_were_seen_along_sparse_rays() {
    // Free space far from the robots is a fan of rays: a wall point's two cells in front can
    // fall between the other map's rays. Asking for that one cell left 69 of 88 agreeing
    // walls at the true placement, below the 4 m a merge needs.
    check_case("small_freiburg");
}

#[test]
fn refuses_to_merge_maps_that_do_not_overlap() {
    check_case("neg_freiburg");
}

#[test]
fn same_input_same_report() {
    let dir = case_dir("pair_freiburg");
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let (mut ra, mut rb) = (run_merge(&dir, a.path()), run_merge(&dir, b.path()));
    ra["elapsed_ms"] = 0.into();
    rb["elapsed_ms"] = 0.into();
    assert_eq!(ra, rb);
}

#[test]
fn unreadable_input_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.yaml");
    std::fs::write(
        &bad,
        "image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n",
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
        .arg("merge")
        .arg(case_dir("pair_freiburg").join("map_0.yaml"))
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("missing.pgm") && err.contains("No such file"),
        "{err}"
    );
    let out = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
        .args(["merge", "--known-pose", "5=1,2,3"])
        .arg(case_dir("pair_freiburg").join("map_0.yaml"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--known-pose 5"));
}

#[test]
fn a_known_pose_is_a_prior_not_the_truth() {
    // A wrong known pose must not drag map 1 away from where the walls say it is.
    let dir = case_dir("pair_freiburg");
    let tmp = tempfile::tempdir().unwrap();
    let report = tmp.path().join("r.json");
    let status = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
        .args(["merge", "--known-pose", "1=3.0,-2.0,0.5", "--report"])
        .arg(&report)
        .arg(dir.join("map_0.yaml"))
        .arg(dir.join("map_1.yaml"))
        .status()
        .unwrap();
    assert!(status.success());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap();
    let t = &r["maps"][1]["transform"];
    let (tx, ty, _) = truth(&dir).map0_from[1];
    let err =
        ((t["x"].as_f64().unwrap() - tx).powi(2) + (t["y"].as_f64().unwrap() - ty).powi(2)).sqrt();
    assert!(err < 0.05, "placed {err} m from the truth");
}

#[test]
fn each_pair_is_logged_only_with_verbose() {
    let dir = case_dir("pair_freiburg");
    let run = |extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
            .env_remove("RUST_LOG")
            .args(extra)
            .arg("merge")
            .arg(dir.join("map_0.yaml"))
            .arg(dir.join("map_1.yaml"))
            .output()
            .unwrap();
        assert!(out.status.success());
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let quiet = run(&[]);
    assert!(!quiet.contains("pair aligned"), "{quiet}");
    assert!(quiet.contains("placed"), "{quiet}");
    let verbose = run(&["-v"]);
    assert!(verbose.contains("pair aligned"), "{verbose}");
}

/// How a robot whose heading drifted `kappa` radians a metre along x maps freiburg-079: its
/// map frame is the building's turned and shifted by `base`, and what it shows at a point is
/// the building there, bent along x about the building's centre.
struct BentBuilding {
    base: engine::Se2,
    centre: nalgebra::Point2<f64>,
    kappa: f64,
}

impl BentBuilding {
    fn world_from_map(&self, p: nalgebra::Point2<f64>) -> nalgebra::Point2<f64> {
        let q = self.base * p;
        let (s, t) = (q.x - self.centre.x, q.y - self.centre.y);
        let phi = self.kappa * s;
        nalgebra::Point2::new(
            self.centre.x + phi.sin() / self.kappa - t * phi.sin(),
            self.centre.y + (1.0 - phi.cos()) / self.kappa + t * phi.cos(),
        )
    }
}

/// Writes the bent map into `dir`; the building's map file, the bent map's, and the bend.
fn bent_building(dir: &Path, kappa: f64) -> (PathBuf, PathBuf, BentBuilding) {
    use engine::geometry::se2;
    use engine::grid::{OccupancyGrid, UNKNOWN};
    let world_yaml =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/maps/freiburg_079_corrected.yaml");
    let world = agent::mapfile::load_map(&world_yaml, &Default::default())
        .unwrap()
        .grid;
    let g = *world.geometry();
    let centre = g.cell_centre_m(i64::from(g.width() / 2), i64::from(g.height() / 2));
    let bend = BentBuilding {
        base: se2(1.5, -0.8, 0.3),
        centre,
        kappa,
    };
    let side = g.width().max(g.height()) + 200;
    let half = 0.5 * f64::from(side) * g.res_m_per_cell();
    let origin = bend.base.inverse() * se2(centre.x - half, centre.y - half, 0.0);
    let geometry = engine::GridGeometry::new(side, side, g.res_m_per_cell(), origin).unwrap();
    let cells = (0..geometry.height())
        .flat_map(|r| (0..geometry.width()).map(move |c| (c, r)))
        .map(|(c, r)| {
            let p = geometry.cell_centre_m(i64::from(c), i64::from(r));
            world.value_at(bend.world_from_map(p)).unwrap_or(UNKNOWN)
        })
        .collect();
    let map = OccupancyGrid::new(geometry, cells).unwrap();
    let saved = agent::mapfile::save_map(
        &map,
        &dir.join("bent.yaml"),
        &agent::mapfile::SaveOptions {
            mode: agent::mapfile::MapMode::Raw,
        },
    )
    .unwrap();
    (world_yaml, saved.yaml, bend)
}

/// The warp a report's `bend.nodes` describe.
fn warp_of(nodes: &[serde_json::Value]) -> engine::warp::Warp {
    let at = |n: &serde_json::Value| (n["at"][0].as_f64().unwrap(), n["at"][1].as_f64().unwrap());
    let (x0, y0) = at(&nodes[0]);
    let cols = nodes.iter().take_while(|n| at(n).1 == y0).count();
    let spacing = at(&nodes[1]).0 - x0;
    let transforms = nodes
        .iter()
        .map(|n| {
            let t = &n["transform"];
            engine::geometry::se2(
                t["x"].as_f64().unwrap(),
                t["y"].as_f64().unwrap(),
                t["theta"].as_f64().unwrap(),
            )
        })
        .collect();
    engine::warp::Warp::new(
        nalgebra::Point2::new(x0, y0),
        spacing,
        (cols, nodes.len() / cols),
        transforms,
    )
    .unwrap()
}

/// `swarm-agent merge EXTRA --report DIR/r.json WORLD BENT`: the bent map's entry.
fn merge_bent(dir: &Path, extra: &[&str], world: &Path, bent: &Path) -> serde_json::Value {
    let report = dir.join("r.json");
    let status = Command::new(env!("CARGO_BIN_EXE_swarm-agent"))
        .arg("merge")
        .args(extra)
        .arg("--report")
        .arg(&report)
        .arg(world)
        .arg(bent)
        .status()
        .unwrap();
    assert!(status.success());
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).unwrap()).unwrap();
    r["maps"][1].clone()
}

/// RMS distance, in cells, between where `carry` puts every fifth wall of the bent map and
/// where it belongs.
fn wall_rms_cells(
    bent: &Path,
    truth: &BentBuilding,
    carry: impl Fn(nalgebra::Point2<f64>) -> nalgebra::Point2<f64>,
) -> f64 {
    let map = agent::mapfile::load_map(bent, &Default::default())
        .unwrap()
        .grid;
    let g = map.geometry();
    let w = g.width() as usize;
    let (n, sum) = map
        .cells()
        .iter()
        .enumerate()
        .filter(|(_, v)| **v == 100)
        .step_by(5)
        .map(|(i, _)| g.cell_centre_m((i % w) as i64, (i / w) as i64))
        .fold((0usize, 0.0), |(n, s), p| {
            (
                n + 1,
                s + (carry(p) - truth.world_from_map(p)).norm_squared(),
            )
        });
    (sum / n as f64).sqrt() / g.res_m_per_cell()
}

#[test]
fn a_map_that_bends_is_bent_onto_the_building_and_rigid_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let (world, bent, truth) = bent_building(tmp.path(), 1f64.to_radians() / 10.0);
    let run = |extra: &[&str]| merge_bent(tmp.path(), extra, &world, &bent);
    let (bent_map, rigid_map) = (run(&["--pieces"]), run(&["--rigid"]));
    assert!(bent_map["bend"]["bent"].as_bool().unwrap(), "{bent_map}");
    assert!(
        bent_map["bend"]["turn_deg"].as_f64().unwrap() > 0.3,
        "{bent_map}"
    );
    assert!(rigid_map["merged"].as_bool().unwrap());
    assert!(rigid_map.get("bend").is_none(), "{rigid_map}");
    // Where the building's walls in the bent map land, against where they belong.
    let t = &rigid_map["transform"];
    let rigid = engine::geometry::se2(
        t["x"].as_f64().unwrap(),
        t["y"].as_f64().unwrap(),
        t["theta"].as_f64().unwrap(),
    );
    let warp = warp_of(bent_map["bend"]["nodes"].as_array().unwrap());
    let bent_rms = wall_rms_cells(&bent, &truth, |p| warp.apply(p));
    let rigid_rms = wall_rms_cells(&bent, &truth, |p| rigid * p);
    assert!(
        bent_rms < 1.0 && bent_rms * 2.0 < rigid_rms,
        "walls RMS: bent {bent_rms:.2} cells, rigid {rigid_rms:.2} cells"
    );
}

#[test]
fn a_map_bent_beyond_the_rigid_verdict_is_merged_bent() {
    // 1.5 degrees per 10 m: the rigid verdict refuses the pair, the bent one places it.
    let tmp = tempfile::tempdir().unwrap();
    let (world, bent, truth) = bent_building(tmp.path(), 1.5f64.to_radians() / 10.0);
    let run = |extra: &[&str]| merge_bent(tmp.path(), extra, &world, &bent);
    assert!(!run(&["--rigid"])["merged"].as_bool().unwrap());
    let m = run(&["--pieces"]);
    assert!(m["merged"].as_bool().unwrap(), "{m}");
    let warp = warp_of(m["bend"]["nodes"].as_array().unwrap());
    let rms = wall_rms_cells(&bent, &truth, |p| warp.apply(p));
    assert!(rms < 1.0, "walls {rms:.2} cells RMS from the truth");
}

#[test]
fn a_live_estimate_bends_a_peer_map_only_when_asked() {
    use agent::node::merger::{EstimateJob, MergeInput, PairKnowledge};
    use agent::node::peers::MapKey;
    use std::collections::BTreeMap;
    use std::sync::Arc;
    let tmp = tempfile::tempdir().unwrap();
    let (world, bent, _) = bent_building(tmp.path(), 1f64.to_radians() / 10.0);
    let load = |p: &Path| {
        Arc::new(
            agent::mapfile::load_map(p, &Default::default())
                .unwrap()
                .grid,
        )
    };
    let key = |robot: &str| MapKey {
        robot: protocol::keys::RobotId::new(robot).unwrap(),
        epoch: 1,
    };
    let input = |robot: &str, grid: Arc<engine::OccupancyGrid>| MergeInput {
        key: key(robot),
        known_cells: grid.known_cells(),
        grid,
        revision: 1,
        features: None,
    };
    let job = |bend: Option<engine::bend::BendOptions>, proven: Vec<engine::merge::ProvenLink>| {
        EstimateJob::new(
            vec![input("me", load(&world)), input("peer", load(&bent))],
            &BTreeMap::new(),
            |_| None,
            Vec::new(),
            PairKnowledge {
                proven,
                ..PairKnowledge::default()
            },
            engine::merge::MergeOptions {
                bend,
                ..Default::default()
            },
        )
        .run()
    };
    // A new pair is on probation first; the second estimate, knowing it, places the peer.
    let first = job(None, Vec::new());
    let found = first.verified[0].alignment.a_map_from_b_map.unwrap();
    let proven = || {
        vec![engine::merge::ProvenLink {
            hint: engine::merge::PairHint {
                i: 0,
                j: 1,
                i_from_j: found,
            },
            min_agree: 0,
        }]
    };
    let run = |bend| {
        let outcome = job(bend, proven());
        outcome.placed.unwrap().get(&key("peer")).cloned().unwrap()
    };
    let rigid = run(None);
    assert!(rigid.warp.is_none());
    assert_eq!(rigid.bend, (0.0, 0.0));
    let bent = run(Some(engine::bend::BendOptions::default()));
    let warp = bent.warp.as_ref().expect("the peer's map is bent");
    assert!(bent.bend.1 > 0.3f64.to_radians(), "{:?}", bent.bend);
    // The peer's points are carried through the warp, not the rigid placement.
    let p = nalgebra::Point2::new(10.0, 2.0);
    assert_eq!(bent.carry(p), warp.apply(p));
    assert_eq!(bent.my_from_map, rigid.my_from_map);
}
