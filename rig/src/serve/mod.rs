//! `rig serve`: the web dashboard of the runs under a logs folder (axum). A list of
//! every run (verdict, scenario, date, key metrics; sorted and filtered in the page), a
//! page per run with its review, two runs side by side, the MCAP download, and a live
//! page of a run started from the browser (telemetry and camera over SSE).
//!
//! It binds 127.0.0.1 by default, serves files only from inside the logs folder
//! (no absolute paths, no `..`, no symlinks out), and starting or stopping a run needs
//! the token given at start-up (`Authorization: Bearer TOKEN`). A live run is tracked:
//! at shutdown (Ctrl-C, SIGTERM) it is interrupted and its record finished before the
//! server returns.

pub mod index;

use std::collections::HashSet;
use std::net::SocketAddr;
use std::path::{Component, Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::{Path as UrlPath, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Redirect, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;
use serde_json::json;
use tokio::sync::broadcast;
use tokio_stream::StreamExt;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::error::{Error, Result};
use crate::record::{Tapped, Topic};
use index::RunIndex;

/// Where the reviews the server makes are kept, inside the logs folder.
pub const REVIEWS_DIR: &str = ".reviews";

#[derive(Debug, Clone)]
pub struct ServeConfig {
    pub logs: PathBuf,
    pub addr: SocketAddr,
    pub token: String,
    /// Where the scenarios a browser may start are.
    pub scenarios: PathBuf,
    pub agent: PathBuf,
}

struct Running {
    rel: String,
    scenario: String,
    cancel: CancellationToken,
}

struct AppState {
    root: PathBuf,
    scenarios: PathBuf,
    token: String,
    agent: PathBuf,
    index: Mutex<RunIndex>,
    live: broadcast::Sender<Tapped>,
    running: Mutex<Option<Running>>,
    cancel: CancellationToken,
    /// The live runs, awaited at shutdown so that their records are finished.
    runs: TaskTracker,
}

type Shared = Arc<AppState>;

/// Why a path was refused.
#[derive(Debug, PartialEq, Eq)]
pub enum Refused {
    /// Not a plain relative path (absolute, `.`, `..`, an empty segment), or through a
    /// symlink that does not lead to something inside the folder.
    Outside,
    NotFound,
}

/// `requested` inside `root` (as the URL gave it, percent-decoded), or why not.
///
/// Only plain paths are taken: segments that are not empty, `.` or `..`, whatever
/// their encoding (the router decodes `%2e` and `%2F` before this sees them). A path
/// through a symlink is refused (403) unless it resolves to something inside the
/// folder, whether or not its target exists, so the answer says nothing about what
/// exists outside; a plain path that does not exist is not found (404).
pub fn resolve_in(root: &Path, requested: &str) -> std::result::Result<PathBuf, Refused> {
    let plain = |segment: &str| !segment.is_empty() && segment != "." && segment != ".." && !segment.contains(['\\', '\0']);
    if !requested.split('/').all(plain) {
        return Err(Refused::Outside);
    }
    let rel = Path::new(requested);
    if !rel.components().all(|c| matches!(c, Component::Normal(_))) {
        return Err(Refused::Outside);
    }
    let canonical_root = root.canonicalize().map_err(|_| Refused::NotFound)?;
    let mut walked = canonical_root.clone();
    for component in rel.components() {
        walked.push(component);
        match std::fs::symlink_metadata(&walked) {
            Ok(m) if m.file_type().is_symlink() => {
                // From here on the path is the link's: inside, or refused either way.
                return match canonical_root.join(rel).canonicalize() {
                    Ok(canonical) if canonical.starts_with(&canonical_root) => Ok(canonical),
                    _ => Err(Refused::Outside),
                };
            }
            Ok(_) => {}
            Err(_) => return Err(Refused::NotFound),
        }
    }
    Ok(walked)
}

fn refused(r: Refused) -> Response {
    match r {
        Refused::Outside => (StatusCode::FORBIDDEN, "refused: only files inside the logs folder are served\n").into_response(),
        Refused::NotFound => (StatusCode::NOT_FOUND, "not found\n").into_response(),
    }
}

fn content_type(path: &Path) -> &'static str {
    match path.extension().and_then(|e| e.to_str()).unwrap_or("") {
        "html" => "text/html; charset=utf-8",
        "png" => "image/png",
        "svg" => "image/svg+xml",
        "jpg" | "jpeg" => "image/jpeg",
        "json" => "application/json",
        "csv" => "text/csv",
        "md" | "txt" | "toml" => "text/plain; charset=utf-8",
        _ => "application/octet-stream",
    }
}

fn file_response(path: &Path, download: bool) -> Response {
    match std::fs::read(path) {
        Ok(bytes) => {
            let mut headers = HeaderMap::new();
            headers.insert(header::CONTENT_TYPE, content_type(path).parse().unwrap_or(header::HeaderValue::from_static("application/octet-stream")));
            if download {
                let name = path.file_name().map(|n| n.to_string_lossy().replace('"', "")).unwrap_or_default();
                if let Ok(v) = format!("attachment; filename=\"{name}\"").parse() {
                    headers.insert(header::CONTENT_DISPOSITION, v);
                }
            }
            (headers, bytes).into_response()
        }
        Err(_) => refused(Refused::NotFound),
    }
}

fn authorized(state: &AppState, headers: &HeaderMap) -> std::result::Result<(), Response> {
    let Some(given) = headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok()) else {
        return Err((StatusCode::UNAUTHORIZED, "starting or stopping runs needs the server's token: Authorization: Bearer TOKEN\n").into_response());
    };
    let want = format!("Bearer {}", state.token);
    // Compared in full, whatever the first difference.
    let same = given.len() == want.len() && given.bytes().zip(want.bytes()).fold(0u8, |acc, (a, b)| acc | (a ^ b)) == 0;
    if same {
        Ok(())
    } else {
        Err((StatusCode::FORBIDDEN, "wrong token\n").into_response())
    }
}

fn running_set(state: &AppState) -> HashSet<String> {
    state.running.lock().map(|r| r.iter().map(|r| r.rel.clone()).collect()).unwrap_or_default()
}

async fn list_runs(State(state): State<Shared>) -> Response {
    let running = running_set(&state);
    let s = state.clone();
    let listed = tokio::task::spawn_blocking(move || {
        let mut index = s.index.lock().map_err(|_| "index lock poisoned".to_string())?;
        let entries = index.refresh(&running);
        if let Err(e) = index.save() {
            tracing::warn!("{e}");
        }
        Ok::<_, String>(entries)
    })
    .await;
    match listed {
        Ok(Ok(entries)) => Json(entries).into_response(),
        Ok(Err(e)) => (StatusCode::INTERNAL_SERVER_ERROR, e).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
    }
}

/// `/runs/PATH.mcap/FILE`: the run's review (made on first visit, and again when the
/// record changed), its files served from the reviews' cache.
async fn run_page(State(state): State<Shared>, UrlPath(rest): UrlPath<String>) -> Response {
    let Some(split) = rest.find(".mcap").map(|i| i + ".mcap".len()) else { return refused(Refused::NotFound) };
    let (rel, file) = rest.split_at(split);
    let mcap = match resolve_in(&state.root, rel) {
        Ok(p) => p,
        Err(r) => return refused(r),
    };
    let Some(file) = file.strip_prefix('/') else { return Redirect::to(&format!("/runs/{rel}/")).into_response() };
    let file = if file.is_empty() { "index.html" } else { file };
    let dir = state.root.join(REVIEWS_DIR).join(rel);
    let index = dir.join("index.html");
    let stale = match (std::fs::metadata(&mcap).and_then(|m| m.modified()), std::fs::metadata(&index).and_then(|m| m.modified())) {
        (Ok(record), Ok(report)) => record > report,
        _ => true,
    };
    if stale {
        let (mcap, dir, link) = (mcap.clone(), dir.clone(), format!("/files/{rel}"));
        let made = tokio::task::spawn_blocking(move || crate::review::review(&mcap, Some(&dir), Some(&link))).await;
        match made {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => return (StatusCode::UNPROCESSABLE_ENTITY, format!("cannot review {rel}: {e}\n")).into_response(),
            Err(e) => return (StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
        }
    }
    match resolve_in(&dir, file) {
        Ok(p) => file_response(&p, false),
        Err(r) => refused(r),
    }
}

async fn download(State(state): State<Shared>, UrlPath(rest): UrlPath<String>) -> Response {
    match resolve_in(&state.root, &rest) {
        Ok(p) if p.is_file() => file_response(&p, p.extension().is_some_and(|e| e == "mcap")),
        Ok(_) => refused(Refused::NotFound),
        Err(r) => refused(r),
    }
}

async fn list_scenarios(State(state): State<Shared>) -> Response {
    let files = crate::run::collect(std::slice::from_ref(&state.scenarios)).unwrap_or_default();
    let names: Vec<String> = files.iter().filter_map(|p| p.strip_prefix(&state.scenarios).ok()).map(|p| p.display().to_string()).collect();
    Json(names).into_response()
}

#[derive(Deserialize)]
struct StartRequest {
    scenario: String,
    #[serde(default)]
    realtime: bool,
}

async fn start_run(State(state): State<Shared>, headers: HeaderMap, Json(request): Json<StartRequest>) -> Response {
    if let Err(r) = authorized(&state, &headers) {
        return r;
    }
    let path = match resolve_in(&state.scenarios, &request.scenario) {
        Ok(p) => p,
        Err(r) => return refused(r),
    };
    // The scenario and every file it names, checked before the run starts.
    let run = match crate::run::PreparedRun::load(&path) {
        Ok(f) => f,
        Err(e) => return (StatusCode::BAD_REQUEST, format!("{e}\n")).into_response(),
    };
    let mcap = crate::run::run_file(&state.root, &run.file.scenario, std::time::SystemTime::now());
    let rel = mcap.strip_prefix(&state.root).map(|p| p.display().to_string()).unwrap_or_default();
    let cancel = state.cancel.child_token();
    {
        let Ok(mut running) = state.running.lock() else { return StatusCode::INTERNAL_SERVER_ERROR.into_response() };
        if let Some(r) = running.as_ref() {
            return (StatusCode::CONFLICT, format!("a run is going on: {}\n", r.rel)).into_response();
        }
        *running = Some(Running { rel: rel.clone(), scenario: run.file.scenario.name.clone(), cancel: cancel.clone() });
    }
    let options = crate::run::RunOptions { logs_dir: state.root.clone(), realtime: request.realtime, gcs: None, default_agent: state.agent.clone(), tap: Some(state.live.clone()) };
    let s = state.clone();
    let name = run.file.scenario.name.clone();
    state.runs.spawn(async move {
        let result = crate::run::run_scenario_to(&run, &options, &mcap, cancel, true).await;
        let message = match &result {
            Ok(e) => format!("run finished: {} ({})", if e.verdict.passed { "PASS" } else { "FAIL" }, e.metrics.cause.as_deref().unwrap_or("cut short")),
            Err(e) => format!("run failed: {e}"),
        };
        let _ = s.live.send(Tapped { topic: Topic::Events, time_ns: 0, json: serde_json::to_vec(&crate::record::topics::Log::line(0, 2, "rig serve", message)).unwrap_or_default().into() });
        if let Ok(mut running) = s.running.lock() {
            *running = None;
        }
    });
    Json(json!({ "file": rel, "scenario": name })).into_response()
}

async fn stop_run(State(state): State<Shared>, headers: HeaderMap) -> Response {
    if let Err(r) = authorized(&state, &headers) {
        return r;
    }
    match state.running.lock().ok().and_then(|r| r.as_ref().map(|r| (r.rel.clone(), r.cancel.clone()))) {
        Some((rel, cancel)) => {
            cancel.cancel();
            Json(json!({ "stopped": rel })).into_response()
        }
        None => (StatusCode::CONFLICT, "no run is going on\n").into_response(),
    }
}

async fn live_status(State(state): State<Shared>) -> Response {
    let r = state.running.lock().ok().and_then(|r| r.as_ref().map(|r| (r.rel.clone(), r.scenario.clone())));
    Json(match r {
        Some((file, scenario)) => json!({ "running": true, "file": file, "scenario": scenario }),
        None => json!({ "running": false }),
    })
    .into_response()
}

/// The live stream: telemetry, frames and images at most a few times a second of wall
/// clock (the world may run ten times faster than that), every log line, the end.
async fn live_events(State(state): State<Shared>) -> Sse<impl tokio_stream::Stream<Item = std::result::Result<Event, std::convert::Infallible>>> {
    let rx = state.live.subscribe();
    let mut last: [Option<Instant>; 3] = [None; 3];
    let stream = tokio_stream::wrappers::BroadcastStream::new(rx).filter_map(move |m| {
        let m = m.ok()?;
        let (event, slot, every) = match m.topic {
            Topic::TruthState => ("truth", Some(0), Duration::from_millis(66)),
            Topic::CameraFrames => ("frame", Some(1), Duration::from_millis(100)),
            Topic::CameraImage => ("image", Some(2), Duration::from_millis(300)),
            Topic::Events | Topic::AgentLog => ("log", None, Duration::ZERO),
            Topic::RunEnd => ("end", None, Duration::ZERO),
            _ => return None,
        };
        if let Some(i) = slot {
            let now = Instant::now();
            if last[i].is_some_and(|t| now.duration_since(t) < every) {
                return None;
            }
            last[i] = Some(now);
        }
        Some(Ok(Event::default().event(event).data(String::from_utf8_lossy(&m.json))))
    });
    // Ends at shutdown: an open live page would otherwise hold the server up forever.
    let stream = futures_util::StreamExt::take_until(stream, state.cancel.clone().cancelled_owned());
    Sse::new(stream).keep_alive(KeepAlive::default())
}

#[derive(Deserialize)]
struct CompareQuery {
    a: String,
    b: String,
}

async fn compare(State(state): State<Shared>, Query(q): Query<CompareQuery>) -> Response {
    for p in [&q.a, &q.b] {
        if let Err(r) = resolve_in(&state.root, p) {
            return refused(r);
        }
    }
    Html(include_str!("assets/compare.html")).into_response()
}

fn router(state: Shared) -> Router {
    Router::new()
        .route("/", get(|| async { Html(include_str!("assets/dashboard.html")) }))
        .route("/live", get(|| async { Html(include_str!("assets/live.html")) }))
        .route("/compare", get(compare))
        .route("/api/runs", get(list_runs).post(start_run))
        .route("/api/runs/stop", post(stop_run))
        .route("/api/scenarios", get(list_scenarios))
        .route("/api/live", get(live_status))
        .route("/api/live/events", get(live_events))
        .route("/runs/{*rest}", get(run_page))
        .route("/files/{*rest}", get(download))
        .with_state(state)
}

/// Serves until `cancel`; prints `listening http://ADDR` once bound (scripts and tests
/// read the port from it).
pub async fn serve(config: ServeConfig, cancel: CancellationToken) -> Result<()> {
    let listener = tokio::net::TcpListener::bind(config.addr).await.map_err(|e| Error::Address { address: config.addr.to_string(), message: e.to_string() })?;
    let local = listener.local_addr().map_err(|e| Error::Address { address: config.addr.to_string(), message: e.to_string() })?;
    println!("listening http://{local}");
    serve_on(listener, config, cancel).await
}

/// Serves on a bound listener until `cancel`.
pub async fn serve_on(listener: tokio::net::TcpListener, config: ServeConfig, cancel: CancellationToken) -> Result<()> {
    std::fs::create_dir_all(&config.logs).map_err(|e| Error::io(&config.logs, e))?;
    let root = config.logs.canonicalize().map_err(|e| Error::io(&config.logs, e))?;
    let scenarios = config.scenarios.canonicalize().map_err(|e| Error::io(&config.scenarios, e))?;
    let (live, _) = broadcast::channel(1024);
    let state = Arc::new(AppState {
        index: Mutex::new(RunIndex::open(&root)),
        root,
        scenarios,
        token: config.token.clone(),
        agent: config.agent.clone(),
        live,
        running: Mutex::new(None),
        cancel: cancel.clone(),
        runs: TaskTracker::new(),
    });
    let runs = state.runs.clone();
    let local = listener.local_addr().map(|a| a.to_string()).unwrap_or_default();
    let shutdown = cancel.clone();
    let served = axum::serve(listener, router(state)).with_graceful_shutdown(async move { shutdown.cancelled().await }).await;
    // The live run (its token a child of `cancel`) ends as interrupted and finishes its
    // record; the server returns only then.
    cancel.cancel();
    runs.close();
    runs.wait().await;
    served.map_err(|e| Error::Address { address: local, message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_paths_inside_the_folder_resolve() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("logs");
        std::fs::create_dir_all(root.join("a")).unwrap();
        std::fs::write(root.join("a/run.mcap"), b"x").unwrap();
        std::fs::write(dir.path().join("secret.txt"), b"s").unwrap();
        std::os::unix::fs::symlink(dir.path().join("secret.txt"), root.join("link.mcap")).unwrap();
        assert!(resolve_in(&root, "a/run.mcap").is_ok());
        assert_eq!(resolve_in(&root, "../secret.txt"), Err(Refused::Outside));
        assert_eq!(resolve_in(&root, "a/../../secret.txt"), Err(Refused::Outside));
        assert_eq!(resolve_in(&root, "/etc/passwd"), Err(Refused::Outside));
        assert_eq!(resolve_in(&root, "link.mcap"), Err(Refused::Outside));
        assert_eq!(resolve_in(&root, "a/none.mcap"), Err(Refused::NotFound));
        assert_eq!(resolve_in(&root, "./a/run.mcap"), Err(Refused::Outside));
    }
}
