//! The experiments page: the list from `GET /api/experiments`, a picker, success-rate plots
//! per material and per terrain (one bar series per controller, the paper's overall figure as
//! a reference line) on 2D canvases, and the results table. While the page is shown it
//! reloads the list every 5 s, every 2 s while an experiment runs.

use std::cell::{Cell, RefCell};

use pptac_protocol::{ExperimentRecord, ExperimentStatus};
use wasm_bindgen::JsCast;
use wasm_bindgen::prelude::*;
use web_sys::{CanvasRenderingContext2d, HtmlElement, HtmlSelectElement};

use super::{api, by_id, canvas_2d, detail_of, document, escape, on, set_text};
use crate::experiments::{
    BarChart, Rect, controller_colour, paper_label, parse_list, pick, plot_keys,
};

/// The plot canvases, in the order of [`plot_keys`].
const PLOT_IDS: [&str; 2] = ["plot-0", "plot-1"];
/// Reload period while an experiment runs, ms.
const POLL_RUNNING_MS: i32 = 2000;
/// Reload period otherwise (while the page is shown), ms.
const POLL_IDLE_MS: i32 = 5000;

const BACKGROUND: &str = "#0b0e13";
const GRID: &str = "#263040";
const TEXT: &str = "#dde3ea";
const DIM: &str = "#8a96a6";
/// The paper's reference line.
const PAPER: &str = "#ff7eb6";

thread_local! {
    static EXPERIMENTS: RefCell<Vec<ExperimentRecord>> = const { RefCell::new(Vec::new()) };
    static CHOSEN: RefCell<Option<String>> = const { RefCell::new(None) };
    static POLL_PENDING: Cell<bool> = const { Cell::new(false) };
}

/// Wires the experiment picker.
pub(super) fn wire() {
    if let Some(select) = by_id::<HtmlSelectElement>("experiments-select") {
        let field = select.clone();
        on(&select, "change", move |_: web_sys::Event| {
            CHOSEN.with(|chosen| *chosen.borrow_mut() = Some(field.value()));
            show();
        });
    }
}

/// Loads the list and shows it (called when the page opens, and by the poll).
pub(super) async fn load() {
    match api("GET", "/api/experiments", None).await {
        Ok((200, text)) => {
            EXPERIMENTS.with(|list| *list.borrow_mut() = parse_list(&text));
            show();
        }
        Ok((404 | 405, _)) => message(
            "Experiments are not available on this server yet (GET /api/experiments answers 404).",
        ),
        Ok((status, text)) => message(&format!(
            "GET /api/experiments failed ({status}): {}",
            detail_of(&text)
        )),
        Err(error) => message(&format!("Server unreachable: {error}")),
    }
}

fn hide(id: &str, hidden: bool) {
    if let Some(element) = by_id::<HtmlElement>(id) {
        element.set_hidden(hidden);
    }
}

/// Shows `text` as the page's empty state, without plots or table.
fn message(text: &str) {
    set_text("experiments-empty", text);
    hide("experiments-empty", false);
    hide("experiments-plots", true);
    hide("experiments-table", true);
}

fn show() {
    EXPERIMENTS.with(|list| {
        let list = list.borrow();
        let chosen = CHOSEN.with(|chosen| chosen.borrow().clone());
        fill_picker(&list, pick(&list, chosen.as_deref()));
        hide("experiments-picker", list.is_empty());
        // New experiments (started from scripts) show up without a reload; a running one
        // is followed closely.
        let running = list
            .iter()
            .any(|experiment| experiment.status == ExperimentStatus::Running);
        schedule_poll(if running {
            POLL_RUNNING_MS
        } else {
            POLL_IDLE_MS
        });
        let Some(experiment) = pick(&list, chosen.as_deref()) else {
            set_text("experiments-status", "");
            message(
                "No experiments with results yet. Start one with POST /api/experiments (API token \
                 needed), e.g. {\"controllers\": [\"force_tracking\"], \"trials_per_cell\": 1}; \
                 its success rates per material and terrain are plotted here.",
            );
            return;
        };
        set_text(
            "experiments-status",
            &format!(
                "{} · {} · {} · {} / {} trials",
                experiment.id,
                experiment.protocol.as_str(),
                experiment.status.as_str(),
                experiment.done_trials,
                experiment.total_trials
            ),
        );
        if !experiment.has_results() {
            let why = experiment
                .error
                .as_deref()
                .map_or_else(String::new, |error| format!(": {error}"));
            message(&format!(
                "{} is {}{why}; no trial has finished yet ({} / {}), the plots appear with its \
                 first results.",
                experiment.id,
                experiment.status.as_str(),
                experiment.done_trials,
                experiment.total_trials
            ));
            return;
        }
        hide("experiments-empty", true);
        hide("experiments-plots", false);
        for (id, key) in PLOT_IDS.iter().zip(plot_keys(experiment)) {
            let chart = BarChart::of(&experiment.cells, key);
            draw(id, &chart, experiment.paper_overall_success_rate);
        }
        fill_table(experiment);
    });
}

fn fill_picker(list: &[ExperimentRecord], shown: Option<&ExperimentRecord>) {
    let Some(select) = by_id::<HtmlSelectElement>("experiments-select") else {
        return;
    };
    let options: String = list
        .iter()
        .rev()
        .map(|experiment| {
            format!(
                "<option value=\"{id}\">{id} · {} · {} ({} / {} trials)</option>",
                experiment.protocol.as_str(),
                experiment.status.as_str(),
                experiment.done_trials,
                experiment.total_trials,
                id = escape(&experiment.id),
            )
        })
        .collect();
    // Refilled only on change: refilling closes the list under the user's pointer.
    if select.inner_html() != options {
        select.set_inner_html(&options);
    }
    if let Some(shown) = shown {
        select.set_value(&shown.id);
    }
}

fn fill_table(experiment: &ExperimentRecord) {
    let rows: String = experiment
        .cells
        .iter()
        .map(|cell| {
            // A controller that does not apply to the terrain (open loop off plane and
            // slope) ran no trial there: N/A, as the paper reports it, not 0.
            let (counts, rate, slips) = if cell.not_applicable {
                ("N/A".to_owned(), "N/A".to_owned(), "N/A".to_owned())
            } else {
                let rate = if cell.trials > 0 {
                    format!(
                        "{:.0} %",
                        100.0 * f64::from(cell.successes) / f64::from(cell.trials)
                    )
                } else {
                    "—".to_owned()
                };
                (
                    format!("{} / {}", cell.successes, cell.trials),
                    rate,
                    format!("{:.1}", cell.mean_slips),
                )
            };
            format!(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{counts}</td><td>{rate}</td><td>{slips}</td><td>{}</td></tr>",
                escape(&cell.controller),
                escape(&cell.material),
                escape(&cell.terrain),
                cell.layers,
                cell.aborted
            )
        })
        .collect();
    if let Some(body) = document()
        .query_selector("#experiments-table tbody")
        .ok()
        .flatten()
    {
        body.set_inner_html(&rows);
    }
    hide("experiments-table", false);
}

fn schedule_poll(after_ms: i32) {
    if POLL_PENDING.with(|pending| pending.replace(true)) {
        return;
    }
    let reload = Closure::once_into_js(|| {
        POLL_PENDING.with(|pending| pending.set(false));
        let shown = by_id::<HtmlElement>("page-experiments").is_some_and(|page| !page.hidden());
        if shown {
            wasm_bindgen_futures::spawn_local(load());
        }
    });
    if let Some(window) = web_sys::window() {
        let _ = window.set_timeout_with_callback_and_timeout_and_arguments_0(
            reload.unchecked_ref(),
            after_ms,
        );
    }
}

/// Rough text width at the 11 px font, px (the canvas's measureText is not bound here).
fn text_width_px(text: &str) -> f64 {
    text.chars().count() as f64 * 6.0
}

/// Draws one grouped bar chart: title, legend (controllers with their totals, the paper's
/// line), y axis in %, one bar per controller and group labelled successes / trials, group
/// labels with their trial counts, the paper's overall rate as a dashed line.
fn draw(id: &str, chart: &BarChart, paper_rate: f64) {
    let Some((canvas, context)) = canvas_2d(id) else {
        return;
    };
    let (width, height) = (f64::from(canvas.width()), f64::from(canvas.height()));
    context.set_fill_style_str(BACKGROUND);
    context.fill_rect(0.0, 0.0, width, height);
    context.set_text_align("left");
    context.set_font("bold 13px sans-serif");
    context.set_fill_style_str(TEXT);
    let _ = context.fill_text(
        &format!("Success rate per {} (%)", chart.key.name()),
        8.0,
        17.0,
    );

    // Legend, wrapped to the canvas width.
    context.set_font("11px sans-serif");
    let (mut x, mut y) = (8.0, 36.0);
    let mut entries: Vec<(String, Option<&str>)> = chart
        .series
        .iter()
        .map(|series| {
            let rate = series
                .total
                .rate()
                .map_or_else(|| "—".to_owned(), |r| format!("{:.0} %", r * 100.0));
            (
                format!(
                    "{} {} / {} ({rate})",
                    series.controller, series.total.successes, series.total.trials
                ),
                None,
            )
        })
        .collect();
    entries.push((paper_label(paper_rate), Some(PAPER)));
    for (index, (label, line_colour)) in entries.iter().enumerate() {
        let entry_width = 16.0 + text_width_px(label) + 14.0;
        if x + entry_width > width - 4.0 && x > 8.0 {
            x = 8.0;
            y += 15.0;
        }
        match line_colour {
            Some(colour) => {
                dashed_line(&context, colour, x, y - 4.0, x + 12.0, y - 4.0);
            }
            None => {
                let series = &chart.series[index];
                context.set_fill_style_str(controller_colour(&series.controller, index));
                context.fill_rect(x, y - 9.0, 11.0, 10.0);
            }
        }
        context.set_fill_style_str(TEXT);
        let _ = context.fill_text(label, x + 16.0, y);
        x += entry_width;
    }

    let area = Rect {
        x: 56.0,
        y: y + 18.0,
        width: width - 66.0,
        height: (height - (y + 18.0) - 50.0).max(20.0),
    };
    let bottom = area.y + area.height;
    // Grid and the y axis, 0-100 %.
    context.set_text_align("right");
    for tick in 0..=4 {
        let rate = f64::from(tick) * 0.25;
        let tick_y = bottom - area.height * rate;
        context.set_fill_style_str(GRID);
        context.fill_rect(area.x, tick_y, area.width, 1.0);
        context.set_fill_style_str(DIM);
        let _ = context.fill_text(
            &format!("{:.0} %", rate * 100.0),
            area.x - 6.0,
            tick_y + 4.0,
        );
    }
    context.save();
    let _ = context.translate(13.0, area.y + area.height / 2.0);
    let _ = context.rotate(-std::f64::consts::FRAC_PI_2);
    context.set_text_align("center");
    let _ = context.fill_text("success rate (%)", 0.0, 0.0);
    context.restore();

    // Bars, each labelled successes / trials.
    let bars = chart.bars(area);
    context.set_text_align("center");
    context.set_font("10px sans-serif");
    for bar in &bars {
        let colour = controller_colour(&chart.series[bar.series].controller, bar.series);
        context.set_fill_style_str(colour);
        // A 0 % bar stays visible as a line on the axis.
        let rect = bar.rect;
        let (top, drawn_height) = if rect.height < 2.0 {
            (bottom - 2.0, 2.0)
        } else {
            (rect.y, rect.height)
        };
        context.fill_rect(rect.x + 1.0, top, (rect.width - 2.0).max(1.0), drawn_height);
        context.set_fill_style_str(TEXT);
        let _ = context.fill_text(
            &format!("{}/{}", bar.tally.successes, bar.tally.trials),
            rect.x + rect.width / 2.0,
            top - 3.0,
        );
    }

    // Group labels with their trial counts, and the x axis title.
    let group_width = area.width / chart.groups.len().max(1) as f64;
    context.set_font("11px sans-serif");
    for (index, (group, trials)) in chart.groups.iter().zip(&chart.group_trials).enumerate() {
        let centre = area.x + group_width * (index as f64 + 0.5);
        context.set_fill_style_str(TEXT);
        let _ = context.fill_text(group, centre, bottom + 15.0);
        context.set_fill_style_str(DIM);
        let _ = context.fill_text(&format!("n = {trials}"), centre, bottom + 28.0);
    }
    let _ = context.fill_text(
        &format!(
            "{} (n = trials per group, all controllers)",
            chart.key.name()
        ),
        area.x + area.width / 2.0,
        height - 5.0,
    );

    // The paper's overall figure across the plot.
    let paper_y = bottom - area.height * paper_rate.clamp(0.0, 1.0);
    dashed_line(
        &context,
        PAPER,
        area.x,
        paper_y,
        area.x + area.width,
        paper_y,
    );
    // Its label on the line, readable over the bars.
    let label = paper_label(paper_rate);
    let label_width = text_width_px(&label) + 8.0;
    let label_x = area.x + area.width - label_width;
    context.set_fill_style_str(BACKGROUND);
    context.fill_rect(label_x, paper_y - 17.0, label_width, 14.0);
    context.set_fill_style_str(PAPER);
    context.set_text_align("left");
    let _ = context.fill_text(&label, label_x + 4.0, paper_y - 6.0);

    let _ = canvas.set_attribute("data-bars", &bars.len().to_string());
    let _ = canvas.set_attribute("data-groups", &chart.groups.join(","));
    let _ = canvas.set_attribute(
        "data-series",
        &chart
            .series
            .iter()
            .map(|series| series.controller.as_str())
            .collect::<Vec<_>>()
            .join(","),
    );
}

fn dashed_line(
    context: &CanvasRenderingContext2d,
    colour: &str,
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
) {
    let dash = js_sys::Array::of2(&JsValue::from_f64(6.0), &JsValue::from_f64(4.0));
    let _ = context.set_line_dash(&dash);
    context.set_stroke_style_str(colour);
    context.set_line_width(2.0);
    context.begin_path();
    context.move_to(x0, y0);
    context.line_to(x1, y1);
    context.stroke();
    let _ = context.set_line_dash(&js_sys::Array::new());
}
