//! The DOM glue: WebSockets in, panels and the 3D view out. Lean on purpose: the page's
//! layout lives in `web/static/index.html`, this code fills it in by element id.

use std::cell::RefCell;
use std::rc::Rc;

use pptac_protocol::{DeviceStatus, ErrorBody, LabEvent, LabEventKind, LabSnapshot, WsMessage};
use pptac_render::{GpuScene, OrbitCamera, SENSOR_NAMES, SceneBuilder, SceneState, wgpu};
use serde_json::Value;
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use web_sys::{
    CanvasRenderingContext2d, Document, Element, HtmlCanvasElement, HtmlElement, HtmlImageElement,
    HtmlInputElement, HtmlSelectElement, MessageEvent, WebSocket, Worker, WorkerOptions,
    WorkerType,
};

use crate::protocol::{self, with_unit};
use map_worker::{ToPage, ToWorker};

mod experiments_page;
mod map_worker;

/// Force shown as a full bar, N.
const FULL_SCALE_FORCE_N: f64 = 5.0;
/// Seconds of history on the slip timeline.
const SLIP_WINDOW_S: f64 = 30.0;
/// Maps per second per sensor the console asks `/ws/maps` for, unless the page's query says
/// `map_rate_hz=` (every third camera frame at 120 Hz).
const DEFAULT_MAP_RATE_HZ: f64 = 40.0;
/// Least time between two draws of the 3D view, ms.
const SCENE_MIN_INTERVAL_MS: f64 = 50.0;
/// Largest share of the page's time the 3D view may take: after a draw of d ms the next waits
/// at least d / share (on a software rasteriser a draw costs tens of milliseconds, and the
/// map panels must not wait for it).
const SCENE_TIME_SHARE: f64 = 0.2;
/// Share of the canvas's pixels the 3D view draws on a software rasteriser (SwiftShader,
/// llvmpipe: every pixel costs a CPU that the lab and the map panels share), per side.
const SOFTWARE_SCENE_SCALE: f64 = 0.5;
/// Least time between two draws of the 3D view on a software rasteriser, ms (its cost there
/// is on the rasteriser's threads, not the page's, so the page cannot measure it).
const SOFTWARE_SCENE_MIN_INTERVAL_MS: f64 = 100.0;

struct Gpu {
    surface: wgpu::Surface<'static>,
    config: wgpu::SurfaceConfiguration,
    scene: GpuScene,
    backend: String,
    /// Whether the adapter rasterises on the CPU (SwiftShader, llvmpipe).
    software: bool,
}

#[derive(Default)]
struct App {
    scene_state: SceneState,
    builder: Option<SceneBuilder>,
    camera: OrbitCamera,
    gpu: Option<Gpu>,
    scene_dirty: bool,
    frames_drawn: u64,
    lab_time_s: f64,
    /// (lab s, sensor index or usize::MAX, detail) of slip events.
    slips: Vec<(f64, usize, String)>,
    grasp_phases: Vec<(f64, String)>,
    events_seen: usize,
    last_scene_draw_ms: f64,
    /// How long the last draw of the 3D view took on the page's thread, ms.
    scene_draw_cost_ms: f64,
    /// The device list as last put into the page.
    devices_html: String,
    drag: Option<(f64, f64)>,
    socket: Option<WebSocket>,
    /// The sensor panels' worker (map stream and panel canvases, `app/map_worker.rs`).
    map_worker: Option<Worker>,
}

type Shared = Rc<RefCell<App>>;

fn document() -> Document {
    web_sys::window()
        .and_then(|window| window.document())
        .expect_throw("no document")
}

fn by_id<T: JsCast>(id: &str) -> Option<T> {
    document().get_element_by_id(id)?.dyn_into::<T>().ok()
}

/// The canvas `id` and its 2D context, when both exist.
fn canvas_2d(id: &str) -> Option<(HtmlCanvasElement, CanvasRenderingContext2d)> {
    let canvas = by_id::<HtmlCanvasElement>(id)?;
    let context = canvas
        .get_context("2d")
        .ok()
        .flatten()?
        .dyn_into::<CanvasRenderingContext2d>()
        .ok()?;
    Some((canvas, context))
}

/// Sets an element's text, touching the DOM only when it changes: a change costs the page a
/// style and layout pass, and most of the 30 states a second change few panels.
fn set_text(id: &str, text: &str) {
    if let Some(element) = document().get_element_by_id(id)
        && element.text_content().as_deref() != Some(text)
    {
        element.set_text_content(Some(text));
    }
}

/// Sets an element's class, touching the DOM only when it changes.
fn set_class(id: &str, class: &str) {
    if let Some(element) = document().get_element_by_id(id)
        && element.class_name() != class
    {
        element.set_class_name(class);
    }
}

fn now_ms() -> f64 {
    web_sys::window()
        .and_then(|window| window.performance())
        .map_or(0.0, |performance| performance.now())
}

fn token() -> String {
    by_id::<HtmlInputElement>("token")
        .map_or_else(String::new, |input| input.value().trim().to_owned())
}

/// Shows `text` in the banner (a warning when `warn`) or hides it, touching the DOM only
/// where something changes (it is set with every state).
fn banner(text: Option<&str>, warn: bool) {
    let Some(element) = by_id::<HtmlElement>("banner") else {
        return;
    };
    if element.hidden() != text.is_none() {
        element.set_hidden(text.is_none());
    }
    set_class("banner", if warn { "banner warn" } else { "banner" });
    if element.text_content().as_deref() != text {
        element.set_text_content(text);
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// Calls the API; returns (status, body text). Errors are transport failures.
async fn api(method: &str, path: &str, body: Option<&Value>) -> Result<(u16, String), String> {
    let window = web_sys::window().ok_or("no window")?;
    let init = web_sys::RequestInit::new();
    init.set_method(method);
    let headers = web_sys::Headers::new().map_err(|e| format!("{e:?}"))?;
    let token = token();
    if !token.is_empty() {
        let _ = headers.set("Authorization", &format!("Bearer {token}"));
    }
    if let Some(body) = body {
        let _ = headers.set("Content-Type", "application/json");
        init.set_body(&JsValue::from_str(&body.to_string()));
    }
    init.set_headers(&headers);
    let promise = window.fetch_with_str_and_init(path, &init);
    let response: web_sys::Response = wasm_bindgen_futures::JsFuture::from(promise)
        .await
        .map_err(|e| format!("{path}: {e:?}"))?
        .dyn_into()
        .map_err(|_| "not a response".to_owned())?;
    let text = match response.text() {
        Ok(promise) => wasm_bindgen_futures::JsFuture::from(promise)
            .await
            .ok()
            .and_then(|value| value.as_string())
            .unwrap_or_default(),
        Err(_) => String::new(),
    };
    Ok((response.status(), text))
}

fn detail_of(text: &str) -> String {
    serde_json::from_str::<ErrorBody>(text)
        .map_or_else(|_| text.chars().take(200).collect(), |body| body.detail)
}

fn on<E: wasm_bindgen::convert::FromWasmAbi + 'static>(
    target: &web_sys::EventTarget,
    event: &str,
    handler: impl FnMut(E) + 'static,
) {
    let closure = Closure::<dyn FnMut(E)>::new(handler);
    let _ = target.add_event_listener_with_callback(event, closure.as_ref().unchecked_ref());
    closure.forget();
}

fn build_sensor_panels() {
    let Some(container) = document().get_element_by_id("sensors") else {
        return;
    };
    let mut html = String::new();
    for (index, name) in SENSOR_NAMES.iter().enumerate() {
        html.push_str(&format!(
            r#"<div class="card sensor" id="sensor-{index}">
<h3>{name} <span id="s{index}-contact" class="badge">—</span> <span id="s{index}-cal" class="badge warn">uncalibrated</span></h3>
<div class="maps">
<figure><img id="s{index}-raw" alt="raw frame of {name}"><figcaption>raw 640×480</figcaption></figure>
<figure><canvas id="s{index}-depth" width="160" height="120"></canvas><figcaption>depth (mm)</figcaption></figure>
<figure><canvas id="s{index}-normal" width="160" height="120"></canvas><figcaption>normals</figcaption></figure>
</div>
<div class="bar" title="force, full scale {FULL_SCALE_FORCE_N} N"><i id="s{index}-bar"></i></div>
<div class="readout"><span>force</span><b id="s{index}-force">— N</b><span>d_tac</span><b id="s{index}-dtac">— mm</b>
<span>area</span><b id="s{index}-area">— mm²</b><span>camera</span><b id="s{index}-fps">— fps</b>
<span>maps</span><b id="s{index}-maps">— fps</b><span>map delay</span><b id="s{index}-delay">— ms</b></div>
<div id="s{index}-empty" class="meta"></div>
</div>"#
        ));
    }
    container.set_inner_html(&html);
}

fn update_state_panels(app: &mut App, state: &LabSnapshot) {
    app.lab_time_s = state.time_s;
    let estop = state.estop;
    set_class("estop", if estop { "estop engaged" } else { "estop" });
    set_text(
        "estop",
        if estop {
            "E-STOP ENGAGED"
        } else {
            "E-STOP (Esc)"
        },
    );
    if let Some(release) = by_id::<HtmlElement>("release") {
        release.set_hidden(!estop);
    }
    let timing = &state.loop_timing;
    set_text(
        "loop",
        &format!(
            "loop {} / {} · {} overruns",
            with_unit(Some(timing.period_p50_ms), 2, "ms"),
            with_unit(Some(timing.period_p99_ms), 2, "ms"),
            timing.overruns
        ),
    );
    set_text("controller-name", &state.controller.name);
    set_text("controller-phase", &state.controller.phase);
    set_text("torque", if state.torque_enabled { "on" } else { "off" });
    let arm = &state.arm;
    let arm_text = if !arm.faults.is_empty() {
        format!("fault: {}", arm.faults.join(", "))
    } else if arm.stopped {
        "stopped".to_owned()
    } else {
        let [x, y, z] = arm.wrist_position_m;
        format!("wrist {x:.3}, {y:.3}, {z:.3} m")
    };
    set_text("arm-status", &arm_text);
    let mut lost = Vec::new();
    let mut html = String::new();
    for device in &state.devices {
        let ok = device.status == DeviceStatus::Ok;
        let status = if ok { "ok" } else { "lost" };
        if !ok {
            lost.push(format!(
                "{}: {}",
                device.device,
                device.error.as_deref().unwrap_or(status)
            ));
        }
        html.push_str(&format!(
            r#"<li><b class="{status}">{status}</b><span>{}</span><span class="meta">{} {}</span></li>"#,
            escape(&device.device),
            escape(&device.backend),
            escape(&device.address)
        ));
    }
    if html != app.devices_html
        && let Some(list) = document().get_element_by_id("devices")
    {
        list.set_inner_html(&html);
        app.devices_html = html;
    }
    let mut uncalibrated = 0;
    for (index, sensor) in state.sensors.iter().enumerate().take(4) {
        let force = sensor.force_n;
        set_text(&format!("s{index}-force"), &with_unit(Some(force), 2, "N"));
        set_text(
            &format!("s{index}-dtac"),
            &with_unit(Some(sensor.deformation_depth_mm), 2, "mm"),
        );
        set_text(
            &format!("s{index}-area"),
            &with_unit(Some(sensor.contact_area_mm2), 1, "mm²"),
        );
        set_text(
            &format!("s{index}-fps"),
            &with_unit(Some(sensor.frame_rate_hz), 0, "fps"),
        );
        let contact = sensor.contact;
        set_text(
            &format!("s{index}-contact"),
            if contact { "contact" } else { "free" },
        );
        set_class(
            &format!("s{index}-contact"),
            if contact { "badge ok" } else { "badge" },
        );
        let calibrated = sensor.calibrated;
        if !calibrated {
            uncalibrated += 1;
        }
        set_text(
            &format!("s{index}-cal"),
            if calibrated {
                "calibrated"
            } else {
                "uncalibrated"
            },
        );
        set_class(
            &format!("s{index}-cal"),
            if calibrated { "badge ok" } else { "badge warn" },
        );
        if let Some(bar) = by_id::<HtmlElement>(&format!("s{index}-bar")) {
            let percent = (force / FULL_SCALE_FORCE_N * 100.0).clamp(0.0, 100.0);
            let width = format!("{percent:.0}%");
            let style = bar.style();
            if style.get_property_value("width").ok().as_deref() != Some(width.as_str()) {
                let _ = style.set_property("width", &width);
            }
        }
    }
    let message = if !lost.is_empty() {
        Some((format!("Device lost: {}", lost.join("; ")), false))
    } else if estop {
        Some((
            "E-stop engaged: torque off, arm stopped. Release needs the API token.".to_owned(),
            true,
        ))
    } else if uncalibrated == 4 {
        Some(("No sensor calibrated yet: depths use the default sensor model. Calibrate on the Calibration page.".to_owned(), true))
    } else {
        None
    };
    banner(
        message.as_ref().map(|(text, _)| text.as_str()),
        message.as_ref().is_some_and(|(_, warn)| *warn),
    );
}

fn push_event(app: &mut App, event: &LabEvent) {
    let kind = event.kind.as_str();
    let time_s = event.time_s;
    let detail = &event.detail;
    match event.kind {
        LabEventKind::Slip => {
            let sensor = event
                .data
                .as_ref()
                .and_then(|data| data["sensor"].as_str())
                .and_then(|name| SENSOR_NAMES.iter().position(|s| *s == name))
                .unwrap_or(usize::MAX);
            app.slips.push((time_s, sensor, detail.clone()));
            set_text(
                "slip-status",
                &format!("last slip at {time_s:.2} s: {detail}"),
            );
        }
        LabEventKind::GraspPhase => {
            app.grasp_phases.push((time_s, detail.clone()));
            if let Some(list) = document().get_element_by_id("grasp-phases") {
                let html: String = app
                    .grasp_phases
                    .iter()
                    .rev()
                    .take(20)
                    .map(|(t, p)| {
                        format!(
                            "<li><span class=\"meta\">{t:.2} s</span> {}</li>",
                            escape(p)
                        )
                    })
                    .collect();
                list.set_inner_html(&html);
            }
        }
        _ => {}
    }
    if let Some(list) = document().get_element_by_id("events") {
        if app.events_seen == 0 {
            list.set_inner_html("");
        }
        app.events_seen += 1;
        if let Ok(item) = document().create_element("li") {
            item.set_inner_html(&format!(
                "<span class=\"meta\">{time_s:.2} s</span><b>{}</b><span>{}</span>",
                escape(kind),
                escape(detail)
            ));
            let _ = list.insert_before(&item, list.first_child().as_ref());
            while list.child_element_count() > 50 {
                if let Some(last) = list.last_element_child() {
                    last.remove();
                }
            }
        }
    }
}

fn draw_slip_timeline(app: &App) {
    let Some((canvas, context)) = canvas_2d("slip") else {
        return;
    };
    let (width, height) = (f64::from(canvas.width()), f64::from(canvas.height()));
    context.set_fill_style_str("#0b0e13");
    context.fill_rect(0.0, 0.0, width, height);
    let row = (height - 14.0) / 4.0;
    context.set_font("10px sans-serif");
    for (index, name) in SENSOR_NAMES.iter().enumerate() {
        let y = f64::from(index as u32) * row;
        context.set_fill_style_str("#263040");
        context.fill_rect(44.0, y + row / 2.0, width - 48.0, 1.0);
        context.set_fill_style_str("#8a96a6");
        let _ = context.fill_text(name, 2.0, y + row / 2.0 + 3.0);
    }
    let now = app.lab_time_s;
    for tick in 0..=3 {
        let seconds = SLIP_WINDOW_S * f64::from(tick) / 3.0;
        let x = width - 4.0 - (width - 48.0) * seconds / SLIP_WINDOW_S;
        let _ = context.fill_text(
            &format!("-{seconds:.0} s"),
            (x - 14.0).max(44.0),
            height - 2.0,
        );
    }
    context.set_fill_style_str("#f25f5c");
    for (time_s, sensor, _) in &app.slips {
        let age = now - time_s;
        if !(0.0..=SLIP_WINDOW_S).contains(&age) {
            continue;
        }
        let x = width - 4.0 - (width - 48.0) * age / SLIP_WINDOW_S;
        let rows: Vec<usize> = if *sensor < 4 {
            vec![*sensor]
        } else {
            (0..4).collect()
        };
        for r in rows {
            context.fill_rect(x - 2.0, f64::from(r as u32) * row + 3.0, 4.0, row - 6.0);
        }
    }
}

fn ws_url(path: &str) -> String {
    let location = document().location().expect_throw("no location");
    let protocol = if location.protocol().unwrap_or_default() == "https:" {
        "wss"
    } else {
        "ws"
    };
    format!("{protocol}://{}{path}", location.host().unwrap_or_default())
}

fn connect_state(shared: &Shared) {
    let Ok(socket) = WebSocket::new(&ws_url("/ws?rate_hz=30")) else {
        return;
    };
    let app = shared.clone();
    let onmessage = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
        let Some(text) = event.data().as_string() else {
            return;
        };
        let message = match serde_json::from_str::<WsMessage>(&text) {
            Ok(message) => message,
            Err(error) => {
                web_sys::console::warn_1(&JsValue::from_str(&format!("/ws message: {error}")));
                return;
            }
        };
        let mut app = app.borrow_mut();
        match message {
            WsMessage::State { state } => {
                protocol::apply_state(&mut app.scene_state, &state);
                app.scene_dirty = true;
                update_state_panels(&mut app, &state);
            }
            WsMessage::Event { event } => push_event(&mut app, &event),
            WsMessage::Lagged { .. } => {}
        }
    });
    socket.set_onmessage(Some(onmessage.as_ref().unchecked_ref()));
    onmessage.forget();
    let onopen = Closure::<dyn FnMut()>::new(|| {
        set_text("link", "live");
        set_class("link", "badge ok");
    });
    socket.set_onopen(Some(onopen.as_ref().unchecked_ref()));
    onopen.forget();
    let app = shared.clone();
    let onclose = Closure::<dyn FnMut()>::new(move || {
        set_text("link", "disconnected: retrying");
        set_class("link", "badge bad");
        banner(
            Some("Lost the connection to the server; retrying every 2 s."),
            false,
        );
        let app = app.clone();
        let retry = Closure::once_into_js(move || connect_state(&app));
        if let Some(window) = web_sys::window() {
            let _ = window
                .set_timeout_with_callback_and_timeout_and_arguments_0(retry.unchecked_ref(), 2000);
        }
    });
    socket.set_onclose(Some(onclose.as_ref().unchecked_ref()));
    onclose.forget();
    shared.borrow_mut().socket = Some(socket);
}

/// The map rate to ask for: the page's `map_rate_hz=` query, else [`DEFAULT_MAP_RATE_HZ`].
fn map_rate_hz() -> f64 {
    let search = document()
        .location()
        .and_then(|l| l.search().ok())
        .unwrap_or_default();
    search
        .trim_start_matches('?')
        .split('&')
        .find_map(|pair| pair.strip_prefix("map_rate_hz="))
        .and_then(|value| value.parse::<f64>().ok())
        .filter(|rate| *rate > 0.0 && *rate <= pptac_protocol::maps::MAX_MAP_RATE_HZ)
        .unwrap_or(DEFAULT_MAP_RATE_HZ)
}

/// Tells the panels' worker which sensors to stream: all four while the console page (their
/// panels) shows, none otherwise.
fn request_map_sensors(app: &App, panels_shown: bool) {
    let Some(worker) = &app.map_worker else {
        return;
    };
    let message = ToWorker::Sensors {
        sensors: shown_sensors(panels_shown),
    };
    if let Ok(text) = serde_json::to_string(&message) {
        let _ = worker.post_message(&JsValue::from_str(&text));
    }
}

fn shown_sensors(panels_shown: bool) -> Vec<String> {
    if panels_shown {
        SENSOR_NAMES.iter().map(|name| (*name).to_owned()).collect()
    } else {
        Vec::new()
    }
}

/// Starts the sensor panels' worker (`map_worker.js`); once it says it is ready, hands it the
/// panels' canvases (`start_panels`). Its statistics, stream state and maps for the 3D view
/// come back as messages.
fn start_map_worker(shared: &Shared) {
    let options = WorkerOptions::new();
    options.set_type(WorkerType::Module);
    let worker = match Worker::new_with_options("./map_worker.js", &options) {
        Ok(worker) => worker,
        Err(error) => {
            for index in 0..4 {
                set_text(
                    &format!("s{index}-empty"),
                    &format!("map panels unavailable (no module worker: {error:?})"),
                );
            }
            return;
        }
    };
    let app = shared.clone();
    let onmessage = Closure::<dyn FnMut(MessageEvent)>::new(move |event: MessageEvent| {
        let data = event.data();
        match data.as_string() {
            Some(text) => match serde_json::from_str::<ToPage>(&text) {
                Ok(message) => on_worker_message(&app, message),
                Err(error) => web_sys::console::warn_1(&JsValue::from_str(&format!(
                    "map worker message: {error}"
                ))),
            },
            None => {
                if let Ok(buffer) = data.dyn_into::<js_sys::ArrayBuffer>() {
                    on_scene_map(&mut app.borrow_mut(), &buffer);
                }
            }
        }
    });
    worker.set_onmessage(Some(onmessage.as_ref().unchecked_ref()));
    onmessage.forget();
    shared.borrow_mut().map_worker = Some(worker);
}

fn on_worker_message(shared: &Shared, message: ToPage) {
    match message {
        ToPage::Ready => start_panels(&shared.borrow()),
        ToPage::Connected { connected } => {
            for index in 0..4 {
                set_text(
                    &format!("s{index}-empty"),
                    if connected {
                        ""
                    } else {
                        "map stream unavailable (/ws/maps); retrying"
                    },
                );
            }
        }
        ToPage::Stats { stats, panels } => {
            if let Some(sensors) = by_id::<Element>("sensors") {
                let _ = sensors.set_attribute("data-map-stats", &stats.to_string());
            }
            for (index, panel) in panels.iter().enumerate() {
                set_text(
                    &format!("s{index}-maps"),
                    &with_unit(Some(panel.maps_per_s), 0, "fps"),
                );
                set_text(
                    &format!("s{index}-delay"),
                    &with_unit(panel.server_delay_ms, 1, "ms"),
                );
            }
        }
    }
}

/// Hands the eight panel canvases to the worker, which paints them from then on (each is
/// marked `data-offscreen`: the page can no longer read it through a 2D context).
fn start_panels(app: &App) {
    let Some(worker) = &app.map_worker else {
        return;
    };
    let canvases = js_sys::Array::new();
    for index in 0..4 {
        for kind in ["depth", "normal"] {
            let Some(canvas) = by_id::<HtmlCanvasElement>(&format!("s{index}-{kind}")) else {
                return;
            };
            let Ok(offscreen) = canvas.transfer_control_to_offscreen() else {
                return;
            };
            let _ = canvas.set_attribute("data-offscreen", "true");
            canvases.push(&offscreen);
        }
    }
    let sensors: js_sys::Array = shown_sensors(current_page() == "console")
        .iter()
        .map(|name| JsValue::from_str(name))
        .collect();
    let start = js_sys::Object::new();
    let fields = [
        ("kind", JsValue::from_str("start")),
        ("ws_url", JsValue::from_str(&ws_url("/ws/maps"))),
        ("wanted_hz", JsValue::from_f64(map_rate_hz())),
        ("sensors", sensors.into()),
        ("canvases", canvases.clone().into()),
    ];
    for (name, value) in fields {
        let _ = js_sys::Reflect::set(&start, &JsValue::from_str(name), &value);
    }
    if let Err(error) = worker.post_message_with_transfer(&start, &canvases) {
        web_sys::console::warn_1(&error);
    }
}

/// A map the worker forwarded for the 3D view: onto its dome.
fn on_scene_map(app: &mut App, buffer: &js_sys::ArrayBuffer) {
    let bytes = js_sys::Uint8Array::new(buffer).to_vec();
    match pptac_protocol::maps::decode(&bytes) {
        Ok(map) => {
            protocol::apply_map(&mut app.scene_state, &map);
            app.scene_dirty = true;
        }
        Err(error) => web_sys::console::warn_1(&JsValue::from_str(&error.to_string())),
    }
}

async fn init_gpu(canvas: HtmlCanvasElement) -> Result<Gpu, String> {
    let mut descriptor = wgpu::InstanceDescriptor::new_without_display_handle();
    descriptor.backends = wgpu::Backends::BROWSER_WEBGPU | wgpu::Backends::GL;
    let instance = wgpu::util::new_instance_with_webgpu_detection(descriptor).await;
    let (width, height) = (canvas.width().max(1), canvas.height().max(1));
    let surface = instance
        .create_surface(wgpu::SurfaceTarget::Canvas(canvas))
        .map_err(|e| format!("no canvas surface: {e}"))?;
    let adapter = instance
        .request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: Some(&surface),
            apply_limit_buckets: false,
        })
        .await
        .map_err(|e| format!("no WebGPU or WebGL2 adapter: {e}"))?;
    let info = adapter.get_info();
    let name = info.name.to_lowercase();
    let software = info.device_type == wgpu::DeviceType::Cpu
        || ["swiftshader", "llvmpipe", "softpipe"]
            .iter()
            .any(|rasteriser| name.contains(rasteriser));
    let backend = match info.backend {
        wgpu::Backend::BrowserWebGpu => "WebGPU".to_owned(),
        wgpu::Backend::Gl => "WebGL2".to_owned(),
        other => format!("{other:?}"),
    };
    let (device, queue) = adapter
        .request_device(&wgpu::DeviceDescriptor {
            label: Some("pptac console"),
            required_limits: wgpu::Limits::downlevel_webgl2_defaults()
                .using_resolution(adapter.limits()),
            ..Default::default()
        })
        .await
        .map_err(|e| format!("no device: {e}"))?;
    let mut config = surface
        .get_default_config(&adapter, width, height)
        .ok_or("the canvas surface supports no format")?;
    // Prefer a plain (non-sRGB) format where offered: GpuScene encodes sRGB itself then.
    let caps = surface.get_capabilities(&adapter);
    if let Some(format) = caps.formats.iter().find(|f| f.is_srgb()) {
        config.format = *format;
    }
    surface.configure(&device, &config);
    let scene = GpuScene::new(device, queue, config.format);
    Ok(Gpu {
        surface,
        config,
        scene,
        backend,
        software,
    })
}

fn render_frame(app: &mut App) {
    let Some(canvas) = by_id::<HtmlCanvasElement>("scene") else {
        return;
    };
    let software = app.gpu.as_ref().is_some_and(|gpu| gpu.software);
    let ratio = web_sys::window()
        .map_or(1.0, |w| w.device_pixel_ratio())
        .clamp(1.0, 2.0)
        * if software { SOFTWARE_SCENE_SCALE } else { 1.0 };
    let width = ((f64::from(canvas.client_width()) * ratio) as u32).clamp(64, 2048);
    let height = ((f64::from(canvas.client_height()) * ratio) as u32).clamp(48, 2048);
    let resized = canvas.width() != width || canvas.height() != height;
    if resized {
        canvas.set_width(width);
        canvas.set_height(height);
    }
    let App {
        gpu,
        builder,
        scene_state,
        camera,
        scene_dirty,
        frames_drawn,
        ..
    } = app;
    let (Some(gpu), Some(builder)) = (gpu.as_mut(), builder.as_mut()) else {
        return;
    };
    if resized || gpu.config.width != width || gpu.config.height != height {
        gpu.config.width = width;
        gpu.config.height = height;
        gpu.surface.configure(gpu.scene.device(), &gpu.config);
    }
    let frame = match gpu.surface.get_current_texture() {
        wgpu::CurrentSurfaceTexture::Success(frame)
        | wgpu::CurrentSurfaceTexture::Suboptimal(frame) => frame,
        wgpu::CurrentSurfaceTexture::Outdated | wgpu::CurrentSurfaceTexture::Lost => {
            gpu.surface.configure(gpu.scene.device(), &gpu.config);
            return;
        }
        _ => return,
    };
    let scene = builder.build(scene_state);
    *scene_dirty = false;
    let view = frame.texture.create_view(&Default::default());
    let encoder = gpu.scene.draw(&scene, camera, &view, width, height);
    gpu.scene.queue().submit([encoder.finish()]);
    gpu.scene.queue().present(frame);
    *frames_drawn += 1;
    if *frames_drawn % 30 == 1 {
        set_text(
            "view-status",
            &format!(
                "{}{} · {} triangles · drag to orbit, wheel to zoom",
                gpu.backend,
                if gpu.software {
                    " (software rasteriser: half resolution, 10 fps at most)"
                } else {
                    ""
                },
                scene.vertices.len() / 3
            ),
        );
        if let Some(canvas) = by_id::<Element>("scene") {
            let _ = canvas.set_attribute("data-frames", &frames_drawn.to_string());
            let _ = canvas.set_attribute("data-backend", &gpu.backend);
            let _ = canvas.set_attribute("data-software", &gpu.software.to_string());
        }
    }
}

fn animation_loop(shared: Shared) {
    let callback: Rc<RefCell<Option<Closure<dyn FnMut()>>>> = Rc::new(RefCell::new(None));
    let again = callback.clone();
    let mut last_slip_draw = 0.0;
    *callback.borrow_mut() = Some(Closure::new(move || {
        {
            let mut app = shared.borrow_mut();
            let now = now_ms();
            let least_interval_ms = if app.gpu.as_ref().is_some_and(|gpu| gpu.software) {
                SOFTWARE_SCENE_MIN_INTERVAL_MS
            } else {
                SCENE_MIN_INTERVAL_MS
            };
            let interval = least_interval_ms.max(app.scene_draw_cost_ms / SCENE_TIME_SHARE);
            if (app.scene_dirty && now - app.last_scene_draw_ms >= interval) || app.frames_drawn < 3
            {
                app.last_scene_draw_ms = now;
                render_frame(&mut app);
                app.scene_draw_cost_ms = now_ms() - now;
            }
            if now - last_slip_draw > 250.0 {
                draw_slip_timeline(&app);
                last_slip_draw = now;
            }
        }
        if let (Some(window), Some(closure)) = (web_sys::window(), again.borrow().as_ref()) {
            let _ = window.request_animation_frame(closure.as_ref().unchecked_ref());
        }
    }));
    if let (Some(window), Some(closure)) = (web_sys::window(), callback.borrow().as_ref()) {
        let _ = window.request_animation_frame(closure.as_ref().unchecked_ref());
    }
}

fn refresh_raw_frames() {
    let stamp = now_ms() as u64;
    for (index, name) in SENSOR_NAMES.iter().enumerate() {
        if let Some(image) = by_id::<HtmlImageElement>(&format!("s{index}-raw")) {
            if image.complete() {
                image.set_src(&format!("/api/sensors/{name}/frame.png?t={stamp}"));
            }
        }
    }
}

fn show_page(name: &str) {
    for page in ["console", "grasp", "experiments", "calibration"] {
        if let Some(section) = by_id::<HtmlElement>(&format!("page-{page}")) {
            section.set_hidden(page != name);
        }
    }
    if let Ok(links) = document().query_selector_all("nav a") {
        for i in 0..links.length() {
            if let Some(link) = links.item(i).and_then(|n| n.dyn_into::<Element>().ok()) {
                let active = link.get_attribute("data-page").as_deref() == Some(name);
                link.set_class_name(if active { "active" } else { "" });
            }
        }
    }
    if name == "calibration" {
        if let Some(frame) = by_id::<Element>("calibration-frame") {
            if frame.get_attribute("src").is_none() {
                let _ = frame.set_attribute("src", "calibration.html");
            }
        }
    }
    if name == "experiments" {
        wasm_bindgen_futures::spawn_local(experiments_page::load());
    }
}

fn select_value(id: &str) -> String {
    by_id::<HtmlSelectElement>(id).map_or_else(String::new, |select| select.value())
}

fn input_number(id: &str) -> Option<f64> {
    by_id::<HtmlInputElement>(id).and_then(|input| input.value().parse().ok())
}

async fn start_grasp() {
    let body = serde_json::json!({
        "controller": select_value("grasp-controller"),
        "target_depth_mm": input_number("grasp-depth"),
        "material": select_value("grasp-material"),
        "layers": input_number("grasp-layers").map(|l| l as u32),
        "terrain": select_value("grasp-terrain"),
    });
    let result = api("POST", "/api/grasp", Some(&body)).await;
    let unavailable = by_id::<HtmlElement>("grasp-unavailable");
    let text = match result {
        Ok((status, text)) if (200..300).contains(&status) => {
            if let Some(u) = &unavailable {
                u.set_hidden(true);
            }
            format!(
                "grasp started: {}",
                text.chars().take(200).collect::<String>()
            )
        }
        Ok((404, _)) => {
            if let Some(u) = &unavailable {
                u.set_hidden(false);
            }
            "not available: this server has no grasp controller yet".to_owned()
        }
        Ok((401, _)) => "enter the API token (printed by pptac serve) in the header".to_owned(),
        Ok((status, text)) => format!("grasp refused ({status}): {}", detail_of(&text)),
        Err(error) => format!("server unreachable: {error}"),
    };
    set_text("grasp-result", &text);
}

async fn set_sim_scene() {
    let terrain = match select_value("grasp-terrain").as_str() {
        "book" => serde_json::json!({"kind": "book", "edge_x_m": 0.0}),
        _ => serde_json::json!({"kind": "flat"}),
    };
    let body = serde_json::json!({
        "terrain": terrain,
        "sheet": {"material": select_value("grasp-material"), "layers": input_number("grasp-layers").map_or(1, |l| l as u32)},
    });
    let text = match api("POST", "/api/sim/scene", Some(&body)).await {
        Ok((status, _)) if (200..300).contains(&status) => "sim scene set".to_owned(),
        Ok((401, _)) => "enter the API token in the header".to_owned(),
        Ok((status, text)) => format!("sim scene refused ({status}): {}", detail_of(&text)),
        Err(error) => format!("server unreachable: {error}"),
    };
    set_text("grasp-result", &text);
}

async fn estop() {
    match api("POST", "/api/estop", None).await {
        Ok((status, _)) if (200..300).contains(&status) => {}
        Ok((status, text)) => banner(
            Some(&format!(
                "E-STOP REQUEST FAILED ({status}): {}",
                detail_of(&text)
            )),
            false,
        ),
        Err(error) => banner(Some(&format!("E-STOP REQUEST FAILED: {error}")), false),
    }
}

async fn release_estop() {
    match api("POST", "/api/estop/release", None).await {
        Ok((status, _)) if (200..300).contains(&status) => {}
        Ok((401, _)) => banner(
            Some("Releasing the e-stop needs the API token (printed by pptac serve)."),
            true,
        ),
        Ok((status, text)) => banner(
            Some(&format!("release refused ({status}): {}", detail_of(&text))),
            false,
        ),
        Err(error) => banner(Some(&format!("server unreachable: {error}")), false),
    }
}

fn wire_controls(shared: &Shared) {
    let doc = document();
    if let Some(button) = doc.get_element_by_id("estop") {
        on(&button, "click", |_: web_sys::Event| {
            wasm_bindgen_futures::spawn_local(estop())
        });
    }
    if let Some(button) = doc.get_element_by_id("release") {
        on(&button, "click", |_: web_sys::Event| {
            wasm_bindgen_futures::spawn_local(release_estop())
        });
    }
    if let Some(input) = by_id::<HtmlInputElement>("token") {
        let storage = web_sys::window().and_then(|w| w.local_storage().ok().flatten());
        if let Some(saved) = storage
            .as_ref()
            .and_then(|s| s.get_item("pptac-token").ok().flatten())
        {
            input.set_value(&saved);
        }
        let field = input.clone();
        on(&input, "change", move |_: web_sys::Event| {
            if let Some(storage) = &storage {
                let _ = storage.set_item("pptac-token", field.value().trim());
            }
        });
    }
    let app = shared.clone();
    on(&doc, "keydown", move |event: web_sys::KeyboardEvent| {
        let typing = event
            .target()
            .and_then(|t| t.dyn_into::<Element>().ok())
            .is_some_and(|element| {
                matches!(element.tag_name().as_str(), "INPUT" | "SELECT" | "TEXTAREA")
            });
        match event.key().as_str() {
            // The e-stop works from anywhere, even while typing.
            "Escape" => wasm_bindgen_futures::spawn_local(estop()),
            "r" | "R" if !typing => {
                let mut app = app.borrow_mut();
                app.camera = OrbitCamera::default();
                app.scene_dirty = true;
            }
            _ => {}
        }
    });
    if let Ok(buttons) = doc.query_selector_all("[data-camera]") {
        for i in 0..buttons.length() {
            let Some(button) = buttons.item(i).and_then(|n| n.dyn_into::<Element>().ok()) else {
                continue;
            };
            let name = button.get_attribute("data-camera").unwrap_or_default();
            let app = shared.clone();
            on(&button, "click", move |_: web_sys::Event| {
                if let Some(camera) = OrbitCamera::preset(&name) {
                    let mut app = app.borrow_mut();
                    app.camera = camera;
                    app.scene_dirty = true;
                }
            });
        }
    }
    if let Some(button) = doc.get_element_by_id("camera-reset") {
        let app = shared.clone();
        on(&button, "click", move |_: web_sys::Event| {
            let mut app = app.borrow_mut();
            app.camera = OrbitCamera::default();
            app.scene_dirty = true;
        });
    }
    if let Some(canvas) = doc.get_element_by_id("scene") {
        let app = shared.clone();
        on(
            &canvas,
            "pointerdown",
            move |event: web_sys::PointerEvent| {
                app.borrow_mut().drag =
                    Some((f64::from(event.client_x()), f64::from(event.client_y())));
            },
        );
        let app = shared.clone();
        on(
            &canvas,
            "pointermove",
            move |event: web_sys::PointerEvent| {
                let mut app = app.borrow_mut();
                let Some((x0, y0)) = app.drag else { return };
                let (x, y) = (f64::from(event.client_x()), f64::from(event.client_y()));
                app.camera.orbit(-(x - x0) * 0.01, (y - y0) * 0.01);
                app.drag = Some((x, y));
                app.scene_dirty = true;
            },
        );
        for name in ["pointerup", "pointerleave"] {
            let app = shared.clone();
            on(&canvas, name, move |_: web_sys::PointerEvent| {
                app.borrow_mut().drag = None
            });
        }
        let app = shared.clone();
        on(&canvas, "wheel", move |event: web_sys::WheelEvent| {
            event.prevent_default();
            let mut app = app.borrow_mut();
            app.camera.zoom(if event.delta_y() > 0.0 {
                1.1
            } else {
                1.0 / 1.1
            });
            app.scene_dirty = true;
        });
    }
    if let Some(form) = doc.get_element_by_id("grasp-form") {
        on(&form, "submit", |event: web_sys::Event| {
            event.prevent_default();
            wasm_bindgen_futures::spawn_local(start_grasp());
        });
    }
    if let Some(button) = doc.get_element_by_id("grasp-scene") {
        on(&button, "click", |_: web_sys::Event| {
            wasm_bindgen_futures::spawn_local(set_sim_scene())
        });
    }
    experiments_page::wire();
    if let Some(window) = web_sys::window() {
        let app = shared.clone();
        on(&window, "hashchange", move |_: web_sys::Event| {
            let page = current_page();
            show_page(&page);
            request_map_sensors(&app.borrow(), page == "console");
        });
    }
}

/// The page the location's hash names (`console` without one).
fn current_page() -> String {
    let hash = document()
        .location()
        .and_then(|l| l.hash().ok())
        .unwrap_or_default();
    let page = hash.trim_start_matches('#');
    if page.is_empty() { "console" } else { page }.to_owned()
}

/// Starts the console: panels, sockets, the renderer, the animation loop.
#[wasm_bindgen(start)]
pub fn start() {
    // The same module starts in the panels' worker (`map_worker::map_worker_main`), where
    // there is no page to build.
    if web_sys::window().is_none() {
        return;
    }
    build_sensor_panels();
    let shared: Shared = Rc::new(RefCell::new(App {
        builder: SceneBuilder::fr3_pptac().ok(),
        scene_dirty: true,
        ..App::default()
    }));
    wire_controls(&shared);
    show_page(&current_page());
    connect_state(&shared);
    start_map_worker(&shared);
    refresh_raw_frames();
    let refresh = Closure::<dyn FnMut()>::new(refresh_raw_frames);
    if let Some(window) = web_sys::window() {
        let _ = window.set_interval_with_callback_and_timeout_and_arguments_0(
            refresh.as_ref().unchecked_ref(),
            500,
        );
    }
    refresh.forget();
    if let Some(canvas) = by_id::<HtmlCanvasElement>("scene") {
        let app = shared.clone();
        wasm_bindgen_futures::spawn_local(async move {
            match init_gpu(canvas).await {
                Ok(gpu) => {
                    set_text("view-status", &format!("{} ready", gpu.backend));
                    let mut app = app.borrow_mut();
                    app.gpu = Some(gpu);
                    app.scene_dirty = true;
                }
                Err(error) => {
                    set_text("view-status", &format!("3D view unavailable: {error}"));
                    if let Some(canvas) = by_id::<Element>("scene") {
                        let _ = canvas.set_attribute("data-error", &error);
                    }
                }
            }
        });
    }
    animation_loop(shared);
}
