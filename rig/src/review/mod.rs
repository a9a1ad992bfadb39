//! `rig review`: a report folder for one run, from its MCAP alone (so old runs and
//! runs cut short review too): `index.html`, the paper's figures and more as PNG and
//! SVG, the metrics and the verdict, and the camera at the moments that matter.

pub mod data;
pub mod plots;

use std::path::{Path, PathBuf};

use plotters::style::RGBColor;

use crate::error::{Error, Result};
use crate::eval::{evaluate, xml_escape, Evaluation};
use data::RunData;
use plots::{Chart, Marker, Series};

const DRONE: RGBColor = RGBColor(31, 119, 180);
const PLATFORM: RGBColor = RGBColor(255, 127, 14);
const ERROR: RGBColor = RGBColor(214, 39, 40);
const GREEN: RGBColor = RGBColor(44, 160, 44);
const GREY: RGBColor = RGBColor(110, 110, 110);

/// The plots of a report, in page order: (file stem, what it shows).
pub const PLOTS: &[(&str, &str)] = &[
    ("altitude", "altitude of the drone and the pad's deck"),
    ("north", "north (x) of the drone and the platform"),
    ("east", "east (y) of the drone and the platform"),
    ("track", "top-down track, touchdown marked"),
    ("pad_frame", "the drone in the pad's own frame (forward along the pad's heading, right of it), from the first detection, pad outline and touchdown marked"),
    ("error", "horizontal distance from the drone to the pad's centre"),
    ("detection", "the agent's stage and each frame's detection"),
    ("wind", "the wind at the vehicle"),
];

/// A written report.
#[derive(Debug, Clone)]
pub struct Report {
    pub dir: PathBuf,
    pub index: PathBuf,
    pub evaluation: Evaluation,
    pub cut_short: bool,
}

fn series(name: &str, color: RGBColor, points: Vec<(f64, f64)>) -> Series {
    Series { name: name.into(), color, points, dots: false }
}

fn charts(d: &RunData) -> Vec<Chart> {
    let t = |f: &dyn Fn(&data::TruthSample) -> f64| d.truth.iter().map(|s| (s.t, f(s))).collect::<Vec<_>>();
    let chart = |stem: &str, title: &str, y: &str, series: Vec<Series>| Chart { file_stem: stem.into(), title: title.into(), x_label: "time (s)".into(), y_label: y.into(), series, markers: Vec::new(), equal_axes: false, y_names: None, bands: fault_bands(d) };
    let touchdown = d.touchdowns.last();
    let mut altitude = chart("altitude", "Altitude", "altitude above ground (m)", vec![series("drone", DRONE, t(&|s| -s.drone_ned[2])), series("pad deck", PLATFORM, t(&|s| -s.platform_ned[2]))]);
    let mut north = chart("north", "North (x) against time", "north (m)", vec![series("drone", DRONE, t(&|s| s.drone_ned[0])), series("platform", PLATFORM, t(&|s| s.platform_ned[0]))]);
    let east = chart("east", "East (y) against time", "east (m)", vec![series("drone", DRONE, t(&|s| s.drone_ned[1])), series("platform", PLATFORM, t(&|s| s.platform_ned[1]))]);
    let mut track = Chart {
        file_stem: "track".into(),
        title: "Top-down track".into(),
        x_label: "east (m)".into(),
        y_label: "north (m)".into(),
        series: vec![series("drone", DRONE, d.truth.iter().map(|s| (s.drone_ned[1], s.drone_ned[0])).collect()), series("platform", PLATFORM, d.truth.iter().map(|s| (s.platform_ned[1], s.platform_ned[0])).collect())],
        markers: Vec::new(),
        equal_axes: true,
        y_names: None,
        bands: Vec::new(),
    };
    if let Some(&(time, p)) = touchdown {
        track.markers.push(Marker { label: format!("touchdown {time:.1} s"), at: (p[1], p[0]), color: GREEN });
        altitude.markers.push(Marker { label: "touchdown".into(), at: (time, -p[2]), color: GREEN });
        north.markers.push(Marker { label: "touchdown".into(), at: (time, p[0]), color: GREEN });
    }
    if let Some((time, p)) = d.crash {
        track.markers.push(Marker { label: format!("crash {time:.1} s"), at: (p[1], p[0]), color: ERROR });
    }
    let error = chart("error", "Horizontal error", "drone to pad centre (m)", vec![series("horizontal error", ERROR, t(&|s| ((s.drone_ned[0] - s.platform_ned[0]).powi(2) + (s.drone_ned[1] - s.platform_ned[1]).powi(2)).sqrt()))]);
    // Stages as a step line; detections as dots on a row of their own below.
    let mut steps = Vec::new();
    for (i, &(time, code)) in d.stages.iter().enumerate() {
        if i > 0 {
            steps.push((time, d.stages[i - 1].1));
        }
        steps.push((time, code));
    }
    if let Some(&(_, code)) = d.stages.last() {
        steps.push((d.end_time_s, code));
    }
    let mut names: Vec<(i32, String)> = vision_contract::telemetry::STAGES.iter().enumerate().map(|(i, n)| (i as i32, n.to_string())).collect();
    names.push((-1, "detected".into()));
    let detection = Chart {
        file_stem: "detection".into(),
        title: "Agent stage and detections".into(),
        x_label: "time (s)".into(),
        y_label: String::new(),
        series: vec![series("stage", DRONE, steps), Series { name: "pad detected".into(), color: GREEN, points: d.frames.iter().filter(|(_, det)| *det).map(|(time, _)| (*time, -1.0)).collect(), dots: true }],
        markers: Vec::new(),
        equal_axes: false,
        y_names: Some(names),
        bands: fault_bands(d),
    };
    let w = |i: usize| d.wind.iter().map(|(time, v)| (*time, v[i])).collect::<Vec<_>>();
    let wind = chart(
        "wind",
        "Wind at the vehicle (air velocity)",
        "m/s",
        vec![
            series("north", DRONE, w(0)),
            series("east", PLATFORM, w(1)),
            series("down", GREY, w(2)),
            series("speed", ERROR, d.wind.iter().map(|(time, v)| (*time, (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())).collect()),
        ],
    );
    vec![altitude, north, east, track, pad_frame(d), error, detection, wind]
}

/// The pad-frame track is drawn this far around the pad at most: a chase that lost
/// the pad by tens of metres would otherwise shrink the landing to a dot.
const PAD_FRAME_REACH_M: f64 = 6.0;

/// The drone in the pad's own frame: what a landing engineer looks at. On a fast run
/// the top-down track spans hundreds of metres and shows a line; here the pad stands
/// still and every approach, loss and abort shows as the drone's path around it.
fn pad_frame(d: &RunData) -> Chart {
    let first_seen = d.frames.iter().find(|(_, seen)| *seen).map(|(t, _)| *t);
    let in_pad = |s: &data::TruthSample| data::pos_in_pad(&s.drone_ned, &s.platform_ned, s.platform_heading);
    let path: Vec<(f64, f64)> = d
        .truth
        .iter()
        .filter(|s| first_seen.is_some_and(|t| s.t >= t))
        .map(|s| in_pad(s))
        .filter(|[f, r]| f.abs() <= PAD_FRAME_REACH_M && r.abs() <= PAD_FRAME_REACH_M)
        .map(|[forward, right]| (right, forward))
        .collect();
    let h = d.pad_size_m / 2.0;
    let outline = vec![(-h, -h), (-h, h), (h, h), (h, -h), (-h, -h)];
    let mut chart = Chart {
        file_stem: "pad_frame".into(),
        title: "The drone in the pad's frame".into(),
        x_label: "right of the pad's heading (m)".into(),
        y_label: "forward along the pad's heading (m)".into(),
        series: vec![series("pad", PLATFORM, outline), series("drone (from the first detection)", DRONE, path)],
        markers: Vec::new(),
        equal_axes: true,
        y_names: None,
        // Not a time plot: the faults' windows have no place on its axes.
        bands: Vec::new(),
    };
    if let Some(&(time, _)) = d.touchdowns.last() {
        if let Some(s) = d.truth.iter().rev().find(|s| s.t <= time).or(d.truth.first()) {
            let [forward, right] = in_pad(s);
            chart.markers.push(Marker { label: format!("touchdown {time:.1} s"), at: (right, forward), color: GREEN });
        }
    }
    chart
}

/// The faults' windows, shaded on every time plot (a fault without an end lasted to
/// the end of the run).
fn fault_bands(d: &RunData) -> Vec<(f64, f64, String)> {
    d.faults.iter().map(|f| (f.start_s, f.end_s.unwrap_or(d.end_time_s), format!("fault {}: {} on {}", f.index, f.kind, f.target))).collect()
}

fn number(v: Option<f64>, unit: &str) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}{unit}"))
}

fn page(d: &RunData, e: &Evaluation, moments: &[(data::Moment, Option<String>)], mcap_name: &str, ulog_link: Option<&str>) -> String {
    let m = &e.metrics;
    let cut_short = !m.completed;
    let (badge, class) = match (cut_short, e.verdict.passed) {
        (true, _) => ("CUT SHORT", "cut"),
        (false, true) => ("PASS", "pass"),
        (false, false) => ("FAIL", "fail"),
    };
    let mut html = String::new();
    html += &format!(
        "<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{name} - landing-rig review</title>\n<style>\nbody{{font-family:sans-serif;margin:1.5em;color:#222}} .badge{{display:inline-block;padding:.2em .6em;border-radius:.3em;color:#fff;font-weight:bold}} .pass{{background:#2a8a2a}} .fail{{background:#c0392b}} .cut{{background:#b9770e}}\n.banner{{background:#fdebd0;border:1px solid #b9770e;padding:.8em;margin:1em 0}} table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:.25em .6em;text-align:left}}\n.plots img{{max-width:100%;border:1px solid #ddd}} .frames{{display:flex;flex-wrap:wrap;gap:1em}} figure{{margin:0}} figure img{{width:320px;border:1px solid #ddd}}\n</style></head><body>\n<h1>{name} <span class=\"badge {class}\" id=\"verdict\">{badge}</span></h1>\n",
        name = xml_escape(&e.scenario)
    );
    if cut_short {
        html += &format!("<div class=\"banner\" id=\"cut-short\"><b>This run was cut short:</b> its record has no /run/end (the rig was killed or crashed). The report shows the record up to its last complete chunk, {:.1} s of simulated time.</div>\n", d.end_time_s);
    }
    html += &format!(
        "<p>Ended: <b>{}</b> {}</p>\n",
        xml_escape(m.cause.as_deref().unwrap_or("cut short")),
        xml_escape(m.detail.as_deref().unwrap_or(""))
    );
    if !e.verdict.failures.is_empty() {
        html += "<ul class=\"failures\">";
        for f in &e.verdict.failures {
            html += &format!("<li>{}</li>", xml_escape(f));
        }
        html += "</ul>\n";
    }
    html += "<h2>Run</h2>\n<table id=\"run\">";
    for key in ["scenario", "scenario_file", "seed", "backend", "start_time_utc", "rig_version", "agent_command", "lockstep"] {
        if let Some(v) = d.metadata.get(key) {
            html += &format!("<tr><th>{key}</th><td>{}</td></tr>", xml_escape(v));
        }
    }
    html += &format!("<tr><th>record</th><td><a href=\"{0}\">{0}</a></td></tr>", xml_escape(mcap_name));
    if let Some(ulog) = ulog_link {
        // PX4's own log, for Flight Review or pyulog.
        html += &format!("<tr><th>PX4 log (ULog)</th><td><a id=\"px4-ulog\" href=\"{0}\">{0}</a></td></tr>", xml_escape(ulog));
    }
    html += "</table>\n";
    html += "<h2>Metrics</h2>\n<table id=\"metrics\">";
    let rows: Vec<(&str, String)> = vec![
        ("landed on pad", m.landed_on_pad.to_string()),
        ("landing rule", m.landing_rule.map_or("-", crate::landing::LandingRule::name).to_string()),
        ("touchdown error", number(m.touchdown_error_m, " m")),
        ("touchdown speed", number(m.touchdown_speed_mps, " m/s")),
        ("time to land", number(m.time_to_land_s, " s")),
        ("tracking efficiency", number(m.tracking_efficiency, "")),
        ("tracking RMSE", number(m.tracking_rmse_m, " m")),
        ("settling time", number(m.settling_time_s, " s")),
        ("pad losses", m.pad_losses.to_string()),
        ("landings aborted", m.aborts.map_or("-".into(), |n| n.to_string())),
        ("lost for good", m.lost_for_good.to_string()),
        ("crashed", m.crashed.to_string()),
        ("frames (dropped)", format!("{} ({})", m.frames, m.frames_dropped)),
        ("simulated time", format!("{:.2} s", m.duration_s)),
    ];
    for (k, v) in rows {
        html += &format!("<tr><th>{k}</th><td>{}</td></tr>", xml_escape(&v));
    }
    html += "</table>\n";
    if !d.faults.is_empty() {
        // What the scenario injected, and when: the shaded windows of the plots.
        html += "<h2>Faults</h2>\n<table id=\"faults\"><tr><th>#</th><th>kind</th><th>target</th><th>parameters</th><th>from</th><th>to</th><th>why</th></tr>";
        for f in &d.faults {
            let to = f.end_s.map_or("the end".to_string(), |t| format!("{t:.3} s"));
            html += &format!(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{:.3} s</td><td>{}</td><td>{}</td></tr>",
                f.index,
                xml_escape(&f.kind),
                xml_escape(&f.target),
                xml_escape(&f.params.to_string()),
                f.start_s,
                to,
                xml_escape(&f.reason)
            );
        }
        html += "</table>\n";
    }
    if !m.steps.is_empty() {
        // The steps' timeline: each a bar from its start to its end on the run's time.
        let span = d.end_time_s.max(m.steps.iter().map(|s| s.end_s).fold(0.0, f64::max)).max(1e-9);
        html += "<h2>Steps</h2>\n<table id=\"steps\"><tr><th>step</th><th>from</th><th>to</th><th>verdict</th><th>timeline</th><th>expected, seen</th></tr>";
        for s in &m.steps {
            let verdict = serde_json::to_value(s.verdict).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
            let colour = match s.verdict {
                crate::record::topics::StepVerdict::Passed => "#2a2",
                crate::record::topics::StepVerdict::Failed => "#d22",
                crate::record::topics::StepVerdict::Skipped => "#aaa",
            };
            let (left, width) = (100.0 * s.start_s / span, (100.0 * (s.end_s - s.start_s) / span).max(0.5));
            let bar = format!("<div style=\"width:240px;background:#eee;height:10px\"><div style=\"margin-left:{left:.2}%;width:{width:.2}%;height:10px;background:{colour}\"></div></div>");
            let words = if s.verdict == crate::record::topics::StepVerdict::Failed { s.describe_failure() } else { s.expected.iter().map(|(k, v)| format!("{k}: {v}")).collect::<Vec<_>>().join("; ") };
            html += &format!("<tr class=\"{verdict}\"><td>{}</td><td>{:.2} s</td><td>{:.2} s</td><td>{verdict}</td><td>{bar}</td><td>{}</td></tr>", xml_escape(&s.name()), s.start_s, s.end_s, xml_escape(&words));
        }
        html += "</table>\n";
    }
    html += "<h2>Plots</h2>\n<div class=\"plots\">\n";
    for (stem, what) in PLOTS {
        html += &format!("<h3>{what}</h3><a href=\"{stem}.svg\"><img class=\"plot\" id=\"plot-{stem}\" src=\"{stem}.png\" alt=\"{what}\"></a>\n");
    }
    html += "</div>\n<h2>Camera</h2>\n<div class=\"frames\">\n";
    if moments.is_empty() {
        html += "<p>No moments to show: the pad was never detected.</p>\n";
    }
    for (moment, file) in moments {
        match file {
            Some(f) => html += &format!("<figure><img src=\"{f}\" alt=\"{0}\"><figcaption>{0}</figcaption></figure>\n", xml_escape(&moment.caption)),
            None => html += &format!("<figure><figcaption>{} (no image recorded)</figcaption></figure>\n", xml_escape(&moment.caption)),
        }
    }
    html += "</div>\n</body></html>\n";
    html
}

/// Writes the report of `mcap` into `out` (default: beside it, `NAME-review/`); the
/// page links the record at `record_link` (default: where it is on disk).
pub fn review(mcap: &Path, out: Option<&Path>, record_link: Option<&str>) -> Result<Report> {
    let d = data::read(mcap)?;
    let evaluation = evaluate(mcap, None).or_else(|e| {
        // Not a run's record at all (no `run` metadata, which every record starts
        // with): nothing to report on, and said so rather than an empty report.
        if d.metadata.is_empty() {
            return Err(e);
        }
        // Cut short before its scenario attachment (a `rig hil` record has none):
        // judge what there is, by nothing.
        let (metrics, _) = crate::eval::metrics(mcap)?;
        Ok::<_, Error>(Evaluation { file: mcap.to_path_buf(), scenario: d.metadata.get("scenario").cloned().unwrap_or_else(|| "unknown".into()), verdict: crate::eval::Verdict { passed: false, failures: vec!["the run was cut short: its record has no /run/end".into()] }, metrics, run: Default::default() })
    })?;
    let dir = match out {
        Some(o) => o.to_path_buf(),
        None => {
            let stem = mcap.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
            mcap.with_file_name(format!("{stem}-review"))
        }
    };
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    for chart in charts(&d) {
        plots::render(&chart, &dir)?;
    }
    let mut moments = Vec::new();
    for m in data::moments(&d) {
        let file = match data::image_at(&d, m.t) {
            Some((_, jpeg)) => {
                let name = format!("{}.jpg", m.name);
                let path = dir.join(&name);
                std::fs::write(&path, jpeg).map_err(|e| Error::io(&path, e))?;
                Some(name)
            }
            None => None,
        };
        moments.push((m, file));
    }
    // The record itself, linked from the page: relative when the report sits beside it.
    let mcap_link = match (record_link, std::path::absolute(mcap), std::path::absolute(&dir)) {
        (Some(link), _, _) => link.to_string(),
        (None, Ok(m), Ok(d)) if m.parent() == d.parent() => format!("../{}", m.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()),
        (None, Ok(m), _) => m.display().to_string(),
        _ => mcap.display().to_string(),
    };
    // PX4's ULog: named relative to the record's folder in the `px4` metadata.
    let ulog_link = d.px4.get("ulog").map(|ulog| match (std::path::absolute(mcap), std::path::absolute(&dir)) {
        (Ok(m), Ok(d)) if m.parent() == d.parent() => format!("../{ulog}"),
        _ => mcap.parent().unwrap_or(Path::new("")).join(ulog).display().to_string(),
    });
    let index = dir.join("index.html");
    let html = page(&d, &evaluation, &moments, &mcap_link, ulog_link.as_deref());
    std::fs::write(&index, html).map_err(|e| Error::io(&index, e))?;
    let cut_short = !evaluation.metrics.completed;
    Ok(Report { dir, index, evaluation, cut_short })
}
