//! The sensor panels' worker: the map stream and the eight panel canvases, off the page's
//! thread.
//!
//! The page hands the panels' canvases to a dedicated worker (`map_worker.js`, which starts
//! this same WASM module in its worker role, [`map_worker_main`]) as `OffscreenCanvas`es.
//! The worker opens `/ws/maps`, keeps the newest map per sensor, paints them once per
//! animation frame, measures its own capture-to-paint latency and adapts the rate it asks for
//! ([`crate::map_paint`]). On the page's thread a WebGL frame on a software rasteriser, a
//! layout or a garbage collection holds every task behind it, the map stream's messages
//! included; here none of that stands between a map's arrival and its paint. The worker
//! tells the page, in [`ToPage`] messages, its statistics once a second (the page puts them
//! on `#sensors`) and whether the stream is up, and forwards each sensor's newest map at most
//! every [`SCENE_MAP_INTERVAL_MS`] for the 3D view's domes.

use std::cell::RefCell;
use std::rc::Rc;

use js_sys::{Array, ArrayBuffer, Reflect, Uint8Array};
use pptac_protocol::maps::{MapMessage, MapRequest};
use serde::{Deserialize, Serialize};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use web_sys::{
    DedicatedWorkerGlobalScope, MessageEvent, OffscreenCanvas, OffscreenCanvasRenderingContext2d,
    WebSocket,
};

use crate::map_paint::{MapRate, PaintStats, PendingMaps};
use crate::protocol::{self, DepthPalette};

/// How often the worker publishes its statistics and adapts the map rate, ms.
const STATS_EVERY_MS: f64 = 1000.0;
/// The quantile of a period's capture-to-paint latencies the map rate adapts to.
const RATE_LATENCY_QUANTILE: f64 = 0.9;
/// Least time between two maps of one sensor forwarded to the page for the 3D view, ms (the
/// 3D view draws at most every 50 ms).
pub const SCENE_MAP_INTERVAL_MS: f64 = 100.0;
/// Wait before the worker opens the stream again after it closed, ms.
const RECONNECT_MS: i32 = 3000;

/// What the page tells the worker (JSON text; the start message, which carries the
/// canvases, is a plain object with `kind: "start"`).
#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ToWorker {
    /// Which sensors to stream (all four while the console page shows, none otherwise).
    Sensors {
        /// Sensor names.
        sensors: Vec<String>,
    },
}

/// Figures of one panel for its readout.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct PanelFigures {
    /// Maps painted per second over the last period.
    pub maps_per_s: f64,
    /// The latest painted map's capture-to-send time on the server, ms.
    pub server_delay_ms: Option<f64>,
}

/// What the worker tells the page (JSON text; maps for the 3D view come as binary
/// `/ws/maps` messages, forwarded as they arrived).
#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ToPage {
    /// The worker runs and listens: the page may send the start message.
    Ready,
    /// The map stream opened (`true`) or closed (`false`, reopened in 3 s).
    Connected {
        /// Whether the stream is open.
        connected: bool,
    },
    /// Once a second: the statistics for `#sensors`' `data-map-stats` and each panel's
    /// readout.
    Stats {
        /// The `data-map-stats` JSON (docs/web.md).
        stats: serde_json::Value,
        /// Per panel, in sensor order.
        panels: [PanelFigures; 4],
    },
}

/// The worker's state.
struct MapWorker {
    scope: DedicatedWorkerGlobalScope,
    ws_url: String,
    socket: Option<WebSocket>,
    /// The depth and normal panels of each sensor.
    panels: Vec<[OffscreenCanvasRenderingContext2d; 2]>,
    pending: PendingMaps<(MapMessage, ArrayBuffer)>,
    stats: PaintStats,
    rate: MapRate,
    /// The sensors the page shows (sent again whenever the stream opens).
    sensors: Option<Vec<String>>,
    palette: DepthPalette,
    rgba: Vec<u8>,
    /// The newest painted map of each sensor not yet forwarded to the page, and when each
    /// sensor's last forward left, ms.
    scene_maps: [Option<ArrayBuffer>; 4],
    scene_sent_ms: [f64; 4],
    /// Maps painted per sensor at the last statistics and when, ms.
    last_stats: ([u64; 4], f64),
    server_delay_ms: [Option<f64>; 4],
    frame_requested: bool,
}

type Shared = Rc<RefCell<MapWorker>>;

fn post(scope: &DedicatedWorkerGlobalScope, message: &ToPage) {
    if let Ok(text) = serde_json::to_string(message) {
        let _ = scope.post_message(&JsValue::from_str(&text));
    }
}

fn now_ms(scope: &DedicatedWorkerGlobalScope) -> f64 {
    scope
        .performance()
        .map_or(0.0, |performance| performance.now())
}

/// The worker's entry point (`map_worker.js` calls it once the module is loaded): listens
/// for the page's start message and says it is ready.
#[wasm_bindgen]
pub fn map_worker_main() {
    let Ok(scope) = js_sys::global().dyn_into::<DedicatedWorkerGlobalScope>() else {
        return;
    };
    let worker: Rc<RefCell<Option<Shared>>> = Rc::new(RefCell::new(None));
    let handler_scope = scope.clone();
    let onmessage = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
        let data = event.data();
        if let Some(text) = data.as_string() {
            if let (Some(shared), Ok(message)) = (
                worker.borrow().as_ref(),
                serde_json::from_str::<ToWorker>(&text),
            ) {
                on_page_message(shared, message);
            }
            return;
        }
        if worker.borrow().is_none()
            && let Some(shared) = start(&handler_scope, &data)
        {
            connect(&shared);
            *worker.borrow_mut() = Some(shared);
        }
    });
    scope.set_onmessage(Some(onmessage.as_ref().unchecked_ref()));
    onmessage.forget();
    post(&scope, &ToPage::Ready);
}

/// Reads the start message: `{ kind: "start", ws_url, wanted_hz, sensors: [names],
/// canvases: [depth, normal of each sensor in order] }`.
fn start(scope: &DedicatedWorkerGlobalScope, data: &JsValue) -> Option<Shared> {
    let field = |name: &str| Reflect::get(data, &JsValue::from_str(name)).ok();
    if field("kind")?.as_string().as_deref() != Some("start") {
        return None;
    }
    let ws_url = field("ws_url")?.as_string()?;
    let wanted_hz = field("wanted_hz")?.as_f64()?;
    let sensors: Array = field("sensors")?.dyn_into().ok()?;
    let sensors = sensors.iter().filter_map(|name| name.as_string()).collect();
    let canvases: Array = field("canvases")?.dyn_into().ok()?;
    let context = |index: u32| -> Option<OffscreenCanvasRenderingContext2d> {
        canvases
            .get(index)
            .dyn_into::<OffscreenCanvas>()
            .ok()?
            .get_context("2d")
            .ok()
            .flatten()?
            .dyn_into()
            .ok()
    };
    let panels = (0..4)
        .map(|sensor| Some([context(2 * sensor)?, context(2 * sensor + 1)?]))
        .collect::<Option<Vec<_>>>()?;
    let now = now_ms(scope);
    Some(Rc::new(RefCell::new(MapWorker {
        scope: scope.clone(),
        ws_url,
        socket: None,
        panels,
        pending: PendingMaps::default(),
        stats: PaintStats::default(),
        rate: MapRate::new(wanted_hz),
        sensors: Some(sensors),
        palette: DepthPalette::default(),
        rgba: Vec::new(),
        scene_maps: Default::default(),
        scene_sent_ms: [f64::NEG_INFINITY; 4],
        last_stats: ([0; 4], now),
        server_delay_ms: [None; 4],
        frame_requested: false,
    })))
}

fn on_page_message(shared: &Shared, message: ToWorker) {
    match message {
        ToWorker::Sensors { sensors } => {
            let mut worker = shared.borrow_mut();
            worker.sensors = Some(sensors.clone());
            worker.send(&MapRequest {
                rate_hz: None,
                sensors: Some(sensors),
            });
        }
    }
}

/// Opens the map stream at the rate asked for now; reopens it 3 s after it closes.
fn connect(shared: &Shared) {
    // The sensors follow once the stream is open (a query cannot say "none").
    let request = MapRequest {
        rate_hz: Some(shared.borrow().rate.rate_hz),
        sensors: None,
    };
    let url = format!("{}?{}", shared.borrow().ws_url, request.query());
    let Ok(socket) = WebSocket::new(&url) else {
        return;
    };
    socket.set_binary_type(web_sys::BinaryType::Arraybuffer);
    let app = shared.clone();
    let onmessage = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
        let Ok(buffer) = event.data().dyn_into::<ArrayBuffer>() else {
            return;
        };
        on_map_message(&app, buffer);
    });
    socket.set_onmessage(Some(onmessage.as_ref().unchecked_ref()));
    onmessage.forget();
    let app = shared.clone();
    let onopen = Closure::<dyn FnMut()>::new(move || {
        let worker = app.borrow();
        worker.send(&MapRequest {
            rate_hz: None,
            sensors: worker.sensors.clone(),
        });
        post(&worker.scope, &ToPage::Connected { connected: true });
    });
    socket.set_onopen(Some(onopen.as_ref().unchecked_ref()));
    onopen.forget();
    let app = shared.clone();
    let onclose = Closure::<dyn FnMut()>::new(move || {
        let scope = app.borrow().scope.clone();
        post(&scope, &ToPage::Connected { connected: false });
        let again = app.clone();
        let retry = Closure::once_into_js(move || connect(&again));
        let _ = scope.set_timeout_with_callback_and_timeout_and_arguments_0(
            retry.unchecked_ref(),
            RECONNECT_MS,
        );
    });
    socket.set_onclose(Some(onclose.as_ref().unchecked_ref()));
    onclose.forget();
    shared.borrow_mut().socket = Some(socket);
}

fn on_map_message(shared: &Shared, buffer: ArrayBuffer) {
    let bytes = Uint8Array::new(&buffer).to_vec();
    let map = match pptac_protocol::maps::decode(&bytes) {
        Ok(map) => map,
        Err(error) => {
            web_sys::console::warn_1(&JsValue::from_str(&error.to_string()));
            return;
        }
    };
    let mut worker = shared.borrow_mut();
    let arrived = now_ms(&worker.scope);
    worker.stats.arrived(map.header.sent_at_s, arrived);
    let sensor = usize::from(map.header.sensor);
    worker.pending.put(sensor, (map, buffer), arrived);
    if !worker.frame_requested {
        worker.frame_requested = true;
        let app = shared.clone();
        let frame = Closure::once_into_js(move || paint(&app));
        let _ = worker
            .scope
            .request_animation_frame(frame.unchecked_ref::<js_sys::Function>());
    }
}

/// Paints every waiting map (once per animation frame), forwards maps for the 3D view, and
/// once a second publishes the statistics and adapts the rate.
fn paint(shared: &Shared) {
    let mut worker = shared.borrow_mut();
    worker.frame_requested = false;
    for (sensor, (map, buffer), _) in worker.pending.take_all() {
        worker.paint_map(sensor, &map);
        let painted_ms = now_ms(&worker.scope);
        worker.stats.painted(
            sensor,
            map.header.captured_at_s,
            map.header.sent_at_s,
            painted_ms,
        );
        worker.server_delay_ms[sensor] =
            Some((map.header.sent_at_s - map.header.captured_at_s) * 1e3);
        if let Some(slot) = worker.scene_maps.get_mut(sensor) {
            *slot = Some(buffer);
        }
    }
    let now = now_ms(&worker.scope);
    worker.forward_scene_maps(now);
    if now - worker.last_stats.1 >= STATS_EVERY_MS {
        worker.publish_stats(now);
    }
}

impl MapWorker {
    /// Sends `request` on the open stream (its fields replace the stream's current ones).
    fn send(&self, request: &MapRequest) {
        let Some(socket) = &self.socket else {
            return;
        };
        if socket.ready_state() != WebSocket::OPEN {
            return;
        }
        if let Ok(text) = serde_json::to_string(request) {
            let _ = socket.send_with_str(&text);
        }
    }

    fn paint_map(&mut self, sensor: usize, map: &MapMessage) {
        let Some([depth, normal]) = self.panels.get(sensor) else {
            return;
        };
        let (width, height) = (u32::from(map.header.width), u32::from(map.header.height));
        self.palette.depth_rgba_into(map, &mut self.rgba);
        put_image(depth, width, height, &self.rgba);
        if !map.normal_rgb.is_empty() {
            protocol::normal_rgba_into(map, &mut self.rgba);
            put_image(normal, width, height, &self.rgba);
        }
    }

    /// Posts each sensor's newest painted map to the page when its last one left at least
    /// [`SCENE_MAP_INTERVAL_MS`] ago (the buffer moves: no copy).
    fn forward_scene_maps(&mut self, now: f64) {
        for sensor in 0..4 {
            if now - self.scene_sent_ms[sensor] < SCENE_MAP_INTERVAL_MS {
                continue;
            }
            let Some(buffer) = self.scene_maps[sensor].take() else {
                continue;
            };
            let transfer = Array::of1(&buffer);
            if self
                .scope
                .post_message_with_transfer(&buffer, &transfer)
                .is_ok()
            {
                self.scene_sent_ms[sensor] = now;
            }
        }
    }

    fn publish_stats(&mut self, now: f64) {
        let period_ms = self
            .stats
            .latency_quantile_since(now - STATS_EVERY_MS, RATE_LATENCY_QUANTILE);
        if let Some(rate_hz) = self.rate.update(period_ms) {
            self.send(&MapRequest {
                rate_hz: Some(rate_hz),
                sensors: None,
            });
        }
        let (counts, since) = self.last_stats;
        let seconds = ((now - since) * 1e-3).max(1e-3);
        let panels = std::array::from_fn(|sensor| PanelFigures {
            maps_per_s: (self.stats.painted[sensor] - counts[sensor]) as f64 / seconds,
            server_delay_ms: self.server_delay_ms[sensor],
        });
        self.last_stats = (self.stats.painted, now);
        let latency = self.stats.latency();
        let server = self.stats.server_latency();
        let stats = serde_json::json!({
            "painted": self.stats.painted,
            "replaced": self.pending.replaced,
            "latency_samples": latency.map_or(0, |l| l.samples),
            "latency_p50_ms": latency.map(|l| l.p50_ms),
            "latency_p99_ms": latency.map(|l| l.p99_ms),
            "latency_max_ms": latency.map(|l| l.max_ms),
            "server_latency_p50_ms": server.map(|l| l.p50_ms),
            "server_latency_p99_ms": server.map(|l| l.p99_ms),
            "rate_hz": self.rate.rate_hz,
            "page_ms": now,
        });
        post(&self.scope, &ToPage::Stats { stats, panels });
    }
}

fn put_image(context: &OffscreenCanvasRenderingContext2d, width: u32, height: u32, rgba: &[u8]) {
    if rgba.len() != (width * height * 4) as usize {
        return;
    }
    if let Ok(image) = web_sys::ImageData::new_with_u8_clamped_array_and_sh(
        wasm_bindgen::Clamped(rgba),
        width,
        height,
    ) {
        let _ = context.put_image_data(&image, 0.0, 0.0);
    }
}
