//! The HTTP view end to end over a real loopback socket, fetched with a raw HTTP/1.1 client.

// Test helpers outside `#[test]` functions may unwrap too.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use agent::http::{View, map_png, serve};
use agent::status::{MapInfo, MergeJson, PeerJson, RefusedJson, StatusJson, XyTheta};
use engine::geometry::se2;
use engine::grid::{FREE, GridGeometry, OCCUPIED, OccupancyGrid, UNKNOWN};
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch};

const WIDTH: u32 = 40;
const HEIGHT: u32 = 30;
const OCCUPIED_CELL: (u32, u32) = (3, 2);
const FREE_CELL: (u32, u32) = (10, 20);
const UNKNOWN_CELL: (u32, u32) = (39, 29);
const PARTLY_OCCUPIED_CELL: (u32, u32) = (5, 5);

/// Fails the test instead of hanging.
async fn within<T>(what: &str, f: impl Future<Output = T>) -> T {
    match tokio::time::timeout(Duration::from_secs(20), f).await {
        Ok(v) => v,
        Err(_) => panic!("timed out: {what}"),
    }
}

/// A 40x30 grid: unknown everywhere but a free block with a wall along row 2 and one cell at
/// occupancy 50.
fn grid() -> OccupancyGrid {
    let geometry = GridGeometry::new(WIDTH, HEIGHT, 0.05, se2(-1.0, -0.5, 0.3)).unwrap();
    let mut g = OccupancyGrid::filled(geometry, UNKNOWN);
    for row in 2..25 {
        for col in 2..30 {
            assert!(g.set(col, row, FREE));
        }
    }
    for col in 2..30 {
        assert!(g.set(col, OCCUPIED_CELL.1, OCCUPIED));
    }
    assert!(g.set(PARTLY_OCCUPIED_CELL.0, PARTLY_OCCUPIED_CELL.1, 50));
    g
}

fn status(robot_id: &str, grid: Option<&OccupancyGrid>) -> StatusJson {
    StatusJson {
        robot_id: robot_id.to_string(),
        swarm: "test".to_string(),
        map_epoch: 3,
        pose: Some(XyTheta {
            x: 0.2,
            y: 0.1,
            theta: 0.0,
        }),
        map: grid.map(|g| MapInfo {
            width: g.width(),
            height: g.height(),
            resolution: g.geometry().res_m_per_cell(),
            origin: XyTheta {
                x: -1.0,
                y: -0.5,
                theta: 0.3,
            },
        }),
        merge: MergeJson {
            estimates: 4,
            last_estimate_ms: 12.5,
            compositions: 2,
            last_compose_ms: 3.0,
            received: 100,
            rejected: 1,
            refused: RefusedJson {
                forged: 1,
                ..RefusedJson::default()
            },
        },
        peers: vec![PeerJson {
            id: "bravo".to_string(),
            alive: true,
            last_seen_s_ago: Some(0.4),
            map_epoch: Some(1),
            grid_revision: Some(7),
            merged: true,
            transform: Some(XyTheta {
                x: 1.5,
                y: -0.25,
                theta: 0.1,
            }),
            bend_m: Some(0.12),
            bend_deg: Some(0.8),
            pose: Some(XyTheta {
                x: 0.5,
                y: 0.3,
                theta: 1.0,
            }),
            pose_sigma_m: Some(0.05),
            pose_sigma_rad: Some(0.01),
            confidence: 0.9,
            older_maps: 0,
            goal: Some([2.0, 1.0]),
        }],
    }
}

struct Reply {
    status: u16,
    /// Header lines, names lower-cased.
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Reply {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }
}

/// One request on its own connection; the server closes it after answering.
async fn get(addr: SocketAddr, path: &str) -> Reply {
    within(path, async {
        let mut stream = TcpStream::connect(addr).await.unwrap();
        let request = format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut raw = Vec::new();
        stream.read_to_end(&mut raw).await.unwrap();
        let split = raw
            .windows(4)
            .position(|w| w == b"\r\n\r\n")
            .expect("end of headers");
        let head = std::str::from_utf8(&raw[..split]).unwrap();
        let body = raw[split + 4..].to_vec();
        let mut lines = head.split("\r\n");
        let status_line = lines.next().unwrap();
        let status: u16 = status_line.split(' ').nth(1).unwrap().parse().unwrap();
        let headers: Vec<(String, String)> = lines
            .map(|l| {
                let (n, v) = l.split_once(':').unwrap();
                (n.trim().to_ascii_lowercase(), v.trim().to_string())
            })
            .collect();
        assert!(
            !headers
                .iter()
                .any(|(n, v)| n == "transfer-encoding" && v.contains("chunked")),
            "this client reads only plain bodies"
        );
        Reply {
            status,
            headers,
            body,
        }
    })
    .await
}

fn json(reply: &Reply) -> serde_json::Value {
    assert_eq!(reply.status, 200);
    assert_eq!(reply.header("content-type"), Some("application/json"));
    assert_eq!(reply.header("cache-control"), Some("no-store"));
    serde_json::from_slice(&reply.body).unwrap()
}

fn xytheta(v: &serde_json::Value) -> (f64, f64, f64) {
    (
        v["x"].as_f64().unwrap(),
        v["y"].as_f64().unwrap(),
        v["theta"].as_f64().unwrap(),
    )
}

fn decode_png(reply: &Reply) -> image::GrayImage {
    assert_eq!(reply.status, 200);
    assert_eq!(reply.header("content-type"), Some("image/png"));
    assert_eq!(reply.header("cache-control"), Some("no-store"));
    image::load_from_memory(&reply.body).unwrap().to_luma8()
}

/// The grey level shown for grid cell `(col, row)`: image rows are flipped.
fn grey_at(img: &image::GrayImage, (col, row): (u32, u32)) -> u8 {
    img.get_pixel(col, HEIGHT - 1 - row).0[0]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_status_map_and_page_and_shuts_down() {
    let listener = within("bind", TcpListener::bind("127.0.0.1:0"))
        .await
        .unwrap();
    let addr = listener.local_addr().unwrap();
    assert_ne!(addr.port(), 0);

    let (view_tx, view_rx) = watch::channel(Arc::new(View {
        status: status("alpha", None),
        merged: None,
    }));
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let server = tokio::spawn(serve(listener, view_rx, async {
        // A dropped sender stops the server too.
        stop_rx.await.ok();
    }));

    // Before any merged map: status without a map, and map.png is 404 with a short text body.
    let before = json(&get(addr, "/status.json").await);
    assert_eq!(before["robot_id"], "alpha");
    assert!(before["map"].is_null());
    let no_map = get(addr, "/map.png").await;
    assert_eq!(no_map.status, 404);
    assert_eq!(no_map.header("cache-control"), Some("no-store"));
    assert!(!no_map.body.is_empty() && no_map.body.len() < 100);

    // The page is self-contained HTML that polls status.json and map.png.
    let page = get(addr, "/").await;
    assert_eq!(page.status, 200);
    assert!(
        page.header("content-type")
            .unwrap()
            .starts_with("text/html")
    );
    let html = String::from_utf8(page.body).unwrap();
    assert!(html.contains("status.json"));
    assert!(html.contains("map.png"));
    assert!(!html.contains("http://") && !html.contains("https://"));

    // Anything else is 404.
    assert_eq!(get(addr, "/nope").await.status, 404);
    assert_eq!(get(addr, "/map.png/x").await.status, 404);

    // A new view replaces what the routes show.
    let merged = Arc::new(grid());
    view_tx.send_replace(Arc::new(View {
        status: status("alpha-2", Some(&merged)),
        merged: Some(Arc::clone(&merged)),
    }));
    let after = json(&get(addr, "/status.json").await);
    assert_eq!(after["robot_id"], "alpha-2");
    assert_eq!(after["map"]["width"], WIDTH);
    assert_eq!(after["map"]["height"], HEIGHT);
    let peers = after["peers"].as_array().unwrap();
    assert_eq!(peers.len(), 1);
    let peer = &peers[0];
    assert_eq!(peer["id"], "bravo");
    assert_eq!(peer["alive"], true);
    assert_eq!(peer["last_seen_s_ago"].as_f64(), Some(0.4));
    assert_eq!(peer["merged"], true);
    assert_eq!(xytheta(&peer["transform"]), (1.5, -0.25, 0.1));
    assert_eq!(xytheta(&peer["pose"]), (0.5, 0.3, 1.0));
    assert_eq!(peer["confidence"].as_f64(), Some(0.9));

    // The map, rows flipped: occupied black, free white (254), unknown 205, 50% in between.
    let img = decode_png(&get(addr, "/map.png").await);
    assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
    assert_eq!(grey_at(&img, OCCUPIED_CELL), 0);
    assert_eq!(grey_at(&img, FREE_CELL), 254);
    assert_eq!(grey_at(&img, UNKNOWN_CELL), 205);
    let half = grey_at(&img, PARTLY_OCCUPIED_CELL);
    assert!((100..=160).contains(&half), "50% occupied drawn as {half}");
    // The wall is on row 2, i.e. image row HEIGHT - 3, and nowhere near the image's row 2.
    assert_eq!(img.get_pixel(OCCUPIED_CELL.0, HEIGHT - 3).0[0], 0);
    assert_ne!(img.get_pixel(OCCUPIED_CELL.0, 2).0[0], 0);
    // Served PNG and map_png agree; asking again gives the same bytes.
    let again = get(addr, "/map.png").await;
    assert_eq!(again.body, map_png(&merged).unwrap());

    // A new merged map is rendered anew, not served from the previous render.
    let mut changed = grid();
    assert!(changed.set(FREE_CELL.0, FREE_CELL.1, OCCUPIED));
    view_tx.send_replace(Arc::new(View {
        status: status("alpha-3", Some(&changed)),
        merged: Some(Arc::new(changed)),
    }));
    let img = decode_png(&get(addr, "/map.png").await);
    assert_eq!(grey_at(&img, FREE_CELL), 0);

    // Shutdown ends the server.
    stop_tx.send(()).unwrap();
    within("server shutdown", server).await.unwrap().unwrap();
    assert!(
        within("connect after shutdown", TcpStream::connect(addr))
            .await
            .is_err()
    );
}

#[test]
fn an_empty_grid_is_an_error_not_a_panic() {
    let geometry = GridGeometry::new(0, 0, 0.05, se2(0.0, 0.0, 0.0)).unwrap();
    let empty = OccupancyGrid::filled(geometry, UNKNOWN);
    assert!(map_png(&empty).is_err());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_client_does_not_hold_shutdown_past_the_grace_period() {
    let listener = within("bind", TcpListener::bind("127.0.0.1:0"))
        .await
        .unwrap();
    let addr = listener.local_addr().unwrap();
    let (_view_tx, view_rx) = watch::channel(Arc::new(View {
        status: status("alpha", None),
        merged: None,
    }));
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let server = tokio::spawn(serve(listener, view_rx, async {
        stop_rx.await.ok();
    }));

    // Half a request, never finished.
    let mut stalled = within("connect", TcpStream::connect(addr)).await.unwrap();
    within("write", stalled.write_all(b"GET /status.json HTTP/1.1\r\n"))
        .await
        .unwrap();
    // The server answers others meanwhile, so it has accepted the stalled one too.
    assert_eq!(get(addr, "/status.json").await.status, 200);

    let started = std::time::Instant::now();
    stop_tx.send(()).unwrap();
    within("server shutdown", server).await.unwrap().unwrap();
    assert!(started.elapsed() >= agent::http::SHUTDOWN_GRACE / 2);
}
