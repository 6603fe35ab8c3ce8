//! The optional read-only HTTP view: `status.json`, the merged map as a PNG, and a live page.
//!
//! Off by default; when enabled it listens on loopback. It only reads: the runtime publishes a
//! [`View`] on a watch channel whenever the status or the merged map changes, and each request
//! takes the latest one. `map.png` is rendered on demand on the blocking pool and kept until the
//! merged map changes, so nothing is rendered when nobody asks, and any number of pages polling
//! once a second cost one render per new map.
//!
//! Routes: `GET /` (the page), `GET /status.json`, `GET /map.png`; anything else is 404.

use crate::status::StatusJson;
use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use engine::grid::{FREE, OccupancyGrid, Palette};
use image::ImageEncoder;
use image::codecs::png::PngEncoder;
use std::future::{Future, IntoFuture};
use std::sync::{Arc, Weak};
use std::time::Duration;
use tokio::sync::{Mutex, Notify, watch};

/// How long in-flight requests may run on after shutdown before [`serve`] stops waiting.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(2);

/// Grey level of a free cell (map_saver's 254, not the scale palette's 255).
const FREE_GREY: u8 = 254;

/// What the HTTP view shows; the runtime replaces it whenever the status or the merged map
/// changes.
#[derive(Debug, Clone)]
pub struct View {
    /// What `/status.json` returns.
    pub status: StatusJson,
    /// The merged map in this robot's map frame, once there is one (what `/map.png` shows).
    pub merged: Option<Arc<OccupancyGrid>>,
}

/// Why the view could not produce a response.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum HttpError {
    /// The grid could not be encoded as a PNG (for example, it has no cells).
    #[error("cannot encode the map as PNG: {0}")]
    Png(image::ImageError),
}

/// Serves the view on `listener` until `shutdown` resolves (graceful shutdown: no new
/// connections, idle ones closed, in-flight requests finish, for at most [`SHUTDOWN_GRACE`]).
pub async fn serve(
    listener: tokio::net::TcpListener,
    view: watch::Receiver<Arc<View>>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    if let Ok(addr) = listener.local_addr() {
        tracing::info!(%addr, "HTTP view listening");
    }
    let shutdown_started = Arc::new(Notify::new());
    let signal = {
        let shutdown_started = Arc::clone(&shutdown_started);
        async move {
            shutdown.await;
            // Stores a permit, so the grace timer starts even if nobody waits yet.
            shutdown_started.notify_one();
        }
    };
    let server = axum::serve(listener, router(view))
        .with_graceful_shutdown(signal)
        .into_future();
    let grace_over = async {
        shutdown_started.notified().await;
        tokio::time::sleep(SHUTDOWN_GRACE).await;
    };
    tokio::select! {
        // Normal end: shutdown came and every connection has closed (or the server failed).
        result = server => result,
        // A client still holds a request open after the grace period: stop waiting for it.
        () = grace_over => {
            tracing::warn!("HTTP view stopped with requests still open");
            Ok(())
        }
    }
}

/// Renders a grid as PNG bytes (8-bit grey). The image's top row is the grid's highest y (grid
/// rows flipped); unknown is grey 205, free white 254, occupied black 0, and other values are
/// shaded linearly like map_saver's scale mode. No robots are drawn on it.
pub fn map_png(grid: &OccupancyGrid) -> Result<Vec<u8>, HttpError> {
    let width = grid.width();
    let height = grid.height();
    let grey = grid.render(Palette::Scale);
    let scale_free = Palette::Scale.shade(FREE);
    let mut flipped = Vec::with_capacity(grey.len());
    // `chunks_exact(0)` panics; a grid without columns has no rows to copy anyway.
    if width > 0 {
        for row in grey.chunks_exact(width as usize).rev() {
            flipped.extend(
                row.iter()
                    .map(|&g| if g == scale_free { FREE_GREY } else { g }),
            );
        }
    }
    let mut png = Vec::new();
    PngEncoder::new(&mut png)
        .write_image(&flipped, width, height, image::ExtendedColorType::L8)
        .map_err(HttpError::Png)?;
    Ok(png)
}

/// What every handler shares.
#[derive(Clone)]
struct AppState {
    /// The latest view.
    view: watch::Receiver<Arc<View>>,
    /// The last `map.png`, held while a render runs so that concurrent requests wait for it
    /// rather than render the same map again.
    png: Arc<Mutex<Option<RenderedPng>>>,
}

/// A rendered merged map and which grid it shows.
struct RenderedPng {
    /// The grid rendered. Weak, so the cache does not keep an old map's cells alive; it still
    /// keeps the allocation, so no later grid can share its address.
    grid: Weak<OccupancyGrid>,
    /// Its PNG.
    png: Bytes,
}

impl AppState {
    /// The view as it is now.
    fn latest(&self) -> Arc<View> {
        Arc::clone(&self.view.borrow())
    }
}

/// The routes over `view`.
fn router(view: watch::Receiver<Arc<View>>) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/status.json", get(status_json))
        .route("/map.png", get(map_png_route))
        .fallback(not_found)
        .with_state(AppState {
            view,
            png: Arc::new(Mutex::new(None)),
        })
}

/// `Cache-Control: no-store`: everything here is live.
const NO_STORE: (header::HeaderName, HeaderValue) =
    (header::CACHE_CONTROL, HeaderValue::from_static("no-store"));

async fn index() -> Response {
    ([NO_STORE], Html(INDEX_HTML)).into_response()
}

async fn status_json(State(state): State<AppState>) -> Response {
    let view = state.latest();
    ([NO_STORE], Json(view.status.clone())).into_response()
}

async fn map_png_route(State(state): State<AppState>) -> Response {
    let Some(grid) = state.latest().merged.clone() else {
        return (StatusCode::NOT_FOUND, [NO_STORE], "no merged map yet\n").into_response();
    };
    let mut cached = state.png.lock().await;
    if let Some(c) = cached.as_ref() {
        if std::ptr::eq(c.grid.as_ptr(), Arc::as_ptr(&grid)) {
            return png_response(c.png.clone());
        }
    }
    let to_render = Arc::clone(&grid);
    let error = match tokio::task::spawn_blocking(move || map_png(&to_render)).await {
        Ok(Ok(png)) => {
            let png = Bytes::from(png);
            *cached = Some(RenderedPng {
                grid: Arc::downgrade(&grid),
                png: png.clone(),
            });
            return png_response(png);
        }
        Ok(Err(e)) => e.to_string(),
        Err(e) => format!("the render task failed: {e}"),
    };
    tracing::warn!(%error, "cannot serve map.png");
    (
        StatusCode::INTERNAL_SERVER_ERROR,
        [NO_STORE],
        format!("cannot render the map: {error}\n"),
    )
        .into_response()
}

fn png_response(png: Bytes) -> Response {
    (
        [
            NO_STORE,
            (header::CONTENT_TYPE, HeaderValue::from_static("image/png")),
        ],
        png,
    )
        .into_response()
}

async fn not_found() -> Response {
    (StatusCode::NOT_FOUND, [NO_STORE], "not found\n").into_response()
}

/// The live page: the merged map reloaded about once a second, robots drawn over it from
/// `status.json`, and a table of peers. Self-contained (no external assets).
const INDEX_HTML: &str = r##"<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>swarm agent</title>
<style>
body { font: 14px system-ui, sans-serif; margin: 1em; background: #eee; color: #222; }
#map { max-width: 100%; image-rendering: pixelated; background: #cdcdcd; border: 1px solid #999; }
#msg { color: #a00; min-height: 1.2em; }
table { border-collapse: collapse; margin-top: 1em; }
th, td { border: 1px solid #bbb; padding: 2px 8px; text-align: left; }
</style>
</head>
<body>
<h1 id="title">swarm agent</h1>
<div id="msg"></div>
<canvas id="map" width="1" height="1"></canvas>
<table>
<thead><tr><th>peer</th><th>alive</th><th>merged</th><th>confidence</th><th>bend</th><th>last seen</th></tr></thead>
<tbody id="peers"></tbody>
</table>
<script>
"use strict";
const canvas = document.getElementById("map"), ctx = canvas.getContext("2d");
let latest = null, map = null;
const msg = text => { document.getElementById("msg").textContent = text; };
// A map-frame point (metres) to image pixels: grid = R(-theta)(p - origin) / resolution,
// column = gx, row = height - gy (the image's top row is the highest y).
function toPixel(info, x, y) {
  const o = info.origin, dx = x - o.x, dy = y - o.y, c = Math.cos(o.theta), s = Math.sin(o.theta);
  return [(c * dx + s * dy) / info.resolution, info.height - (-s * dx + c * dy) / info.resolution];
}
function drawRobot(info, pose, label, colour) {
  const [px, py] = toPixel(info, pose.x, pose.y);
  const r = Math.max(4, canvas.width / 150), a = pose.theta - info.origin.theta;
  ctx.fillStyle = ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1, r / 3);
  ctx.beginPath(); ctx.arc(px, py, r, 0, 2 * Math.PI); ctx.fill();
  ctx.beginPath(); ctx.moveTo(px, py);
  ctx.lineTo(px + 2.5 * r * Math.cos(a), py - 2.5 * r * Math.sin(a)); ctx.stroke();
  ctx.font = Math.round(3 * r) + "px sans-serif";
  ctx.fillText(label, px + 1.5 * r, py - 1.5 * r);
}
// Each peer in its own colour, the same on the map and in the table; grey when not alive.
const PALETTE = ["#06c", "#e69f00", "#009e73", "#cc79a7", "#56b4e9", "#d55e00", "#7a5", "#95c"];
const colourOf = (p, k) => p.alive ? PALETTE[k % PALETTE.length] : "#888";
function drawGoal(info, goal, colour) {
  const [px, py] = toPixel(info, goal[0], goal[1]);
  const r = Math.max(4, canvas.width / 150);
  ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1, r / 3);
  ctx.beginPath(); ctx.arc(px, py, 1.5 * r, 0, 2 * Math.PI); ctx.stroke();
  ctx.beginPath(); ctx.moveTo(px - r, py - r); ctx.lineTo(px + r, py + r);
  ctx.moveTo(px - r, py + r); ctx.lineTo(px + r, py - r); ctx.stroke();
}
function draw() {
  if (!map) return;
  if (canvas.width !== map.naturalWidth || canvas.height !== map.naturalHeight) {
    canvas.width = map.naturalWidth; canvas.height = map.naturalHeight;
  }
  ctx.drawImage(map, 0, 0);
  const info = latest && latest.map;
  // The image and the status are fetched apart; draw robots only when they agree on the map.
  if (!info || info.width !== canvas.width || info.height !== canvas.height) return;
  latest.peers.forEach((p, k) => {
    if (p.goal) drawGoal(info, p.goal, colourOf(p, k));
    if (p.pose) drawRobot(info, p.pose, p.id, colourOf(p, k));
  });
  if (latest.pose) drawRobot(info, latest.pose, latest.robot_id, "#d00");
}
function table(peers) {
  const body = document.getElementById("peers");
  body.replaceChildren();
  peers.forEach((p, k) => {
    const row = body.insertRow();
    const seen = p.last_seen_s_ago == null ? "never" : p.last_seen_s_ago.toFixed(1) + " s ago";
    // How far its map was bent into mine where it has walls.
    const bend = p.bend_m == null ? "" : p.bend_m.toFixed(2) + " m / " + p.bend_deg.toFixed(1) + "\u00b0";
    for (const text of [p.id, p.alive ? "yes" : "no", p.merged ? "yes" : "no", p.confidence.toFixed(2), bend, seen]) {
      row.insertCell().textContent = text;
    }
    row.cells[0].style.color = colourOf(p, k);
  });
}
const loadMap = () => new Promise(resolve => {
  const img = new Image();
  img.onload = () => resolve(img);
  img.onerror = () => resolve(null);
  img.src = "map.png?t=" + Date.now();
});
async function tick() {
  try {
    const r = await fetch("status.json", { cache: "no-store" });
    if (!r.ok) throw new Error("status.json: HTTP " + r.status);
    latest = await r.json();
    document.getElementById("title").textContent = latest.robot_id + " (swarm " + latest.swarm + ")";
    table(latest.peers);
    const img = await loadMap();
    if (img) map = img;
    msg(img ? "" : "no merged map yet");
    draw();
  } catch (e) {
    msg(String(e));
  }
  setTimeout(tick, 1000);
}
tick();
</script>
</body>
</html>
"##;
