//! The reports in a real browser: headless Chromium (Debian's `chromium` package) opens the
//! session, campaign and random-rig campaign pages from disk and the tests assert that every figure rendered (its
//! title, both axes with their titles and tick labels, a legend entry per series, and as many
//! points, rectangles or circles as the page says it drew, with a non-empty bounding box),
//! that the page made no network request but its own file and logged no error.
//!
//! These need Chromium, which a fresh machine does not have, so they are ignored by default:
//!
//! ```sh
//! apt-get install -y chromium
//! cargo test -p tankbench-tests --test report_browser -- --ignored
//! ```
//!
//! (`TANKBENCH_CHROMIUM=/path/to/chromium` picks another binary.) Without Chromium they fail,
//! they never pass silently.

use std::path::Path;
use std::time::Duration;

use serde_json::Value;
use tankbench_tests::browser::Browser;
use tankbench_tests::{TempDir, bench_run, command, run_timeout, ws_path};

const T: Duration = Duration::from_secs(300);

/// Collects, per figure, what the browser rendered.
const INSPECT: &str = r#"(() => {
  const out = {
    title: document.title,
    resources: performance.getEntriesByType('resource').map(e => e.name),
    figures: []
  };
  for (const f of document.querySelectorAll('figure.chart')) {
    const svg = f.querySelector('svg');
    const r = svg.getBoundingClientRect();
    const axes = {};
    for (const a of f.querySelectorAll('g.axis')) {
      const kind = a.getAttribute('class').split(' ')[1];
      const t = a.querySelector('text.axis-title');
      axes[kind] = {
        title: t ? t.textContent : '',
        ticks: [...a.querySelectorAll('g.tick text')].filter(x => x.getBBox().width > 0).length
      };
    }
    const legend = [...f.querySelectorAll('g.legend-item')].map(l => ({
      name: l.getAttribute('data-name'), width: l.getBBox().width
    }));
    const series = [...f.querySelectorAll('g.series')].map(s => {
      let drawn = 0;
      for (const p of s.querySelectorAll('polyline, polygon')) drawn += p.points.numberOfItems;
      drawn += s.querySelectorAll('rect, circle, line').length;
      const bb = s.getBBox();
      return {
        name: s.getAttribute('data-name'), mark: s.getAttribute('data-mark'),
        claimed: Number(s.getAttribute('data-points')), drawn, w: bb.width, h: bb.height
      };
    });
    out.figures.push({
      id: f.id, title: f.getAttribute('data-title'),
      caption: f.querySelector('figcaption').textContent,
      width: r.width, height: r.height, axes, legend, series,
      noData: f.querySelector('.no-data') !== null
    });
  }
  return out;
})()"#;

/// Open `page` in Chromium and check every figure; returns the inspection.
fn check_page(page: &Path, figures: &[&str]) -> Value {
    let mut b = Browser::start().expect("start headless Chromium (apt-get install chromium)");
    let url = b.open(page).expect("open the report");
    let v = b.eval(INSPECT).expect("inspect the page");
    let log = b.log();
    assert!(
        log.requests.contains(&url),
        "the page load was not seen: {:?}",
        log.requests
    );
    assert!(
        log.requests.iter().all(|u| u == &url),
        "the page requested more than itself: {:?}",
        log.requests
    );
    assert!(
        log.errors.is_empty(),
        "the page logged errors: {:?}",
        log.errors
    );
    assert_eq!(v["resources"], serde_json::json!([]), "resources fetched");
    let figs = v["figures"].as_array().expect("figures");
    let ids: Vec<&str> = figs.iter().map(|f| f["id"].as_str().unwrap()).collect();
    assert_eq!(ids, figures, "figures on the page");
    for f in figs {
        let id = f["id"].as_str().unwrap();
        let caption = f["caption"].as_str().unwrap();
        assert!(
            !caption.is_empty() && f["title"] == f["caption"],
            "{id}: title {caption:?}"
        );
        assert!(
            f["width"].as_f64().unwrap() > 300.0 && f["height"].as_f64().unwrap() > 100.0,
            "{id}: the chart is not laid out: {} x {}",
            f["width"],
            f["height"]
        );
        assert!(!f["noData"].as_bool().unwrap(), "{id}: no data drawn");
        for axis in ["x", "y"] {
            let a = &f["axes"][axis];
            assert!(
                !a["title"].as_str().unwrap_or("").is_empty(),
                "{id}: axis {axis} has no title"
            );
            assert!(
                a["ticks"].as_u64().unwrap_or(0) >= 2,
                "{id}: axis {axis}: {} tick labels rendered",
                a["ticks"]
            );
        }
        let series = f["series"].as_array().unwrap();
        let legend = f["legend"].as_array().unwrap();
        let names: Vec<&Value> = series.iter().map(|s| &s["name"]).collect();
        let entries: Vec<&Value> = legend.iter().map(|l| &l["name"]).collect();
        assert_eq!(entries, names, "{id}: legend entries against series");
        for l in legend {
            assert!(
                l["width"].as_f64().unwrap() > 10.0,
                "{id}: legend entry {} not rendered",
                l["name"]
            );
        }
        let mut any = false;
        for s in series {
            let name = &s["name"];
            assert_eq!(
                s["claimed"], s["drawn"],
                "{id}/{name}: points the page says it drew against points in the DOM"
            );
            let drawn = s["drawn"].as_u64().unwrap();
            any |= drawn > 0;
            if drawn >= 2 {
                assert!(
                    s["w"].as_f64().unwrap() > 0.0 || s["h"].as_f64().unwrap() > 0.0,
                    "{id}/{name}: empty bounding box"
                );
            }
        }
        assert!(any, "{id}: nothing drawn");
    }
    v
}

#[test]
#[ignore = "needs chromium: apt-get install chromium; cargo test -p tankbench-tests --test report_browser -- --ignored"]
fn session_report_renders_every_figure_in_chromium_without_network_or_errors() {
    let tmp = TempDir::new("browser-session");
    let out = tmp.join("run");
    bench_run(&ws_path("scenarios/pi-leak.toml"), &out, &[], T).assert_success("bench run");
    run_timeout(command("bench").arg("report").arg(&out), T).assert_success("bench report");
    let v = check_page(
        &out.join("report.html"),
        &[
            "fig-levels",
            "fig-pump",
            "fig-residual",
            "fig-cusum",
            "fig-rls",
            "fig-leak",
            "fig-timeline",
        ],
    );
    // The levels: H1, H2, the setpoint and the onset, with hundreds of points for H1.
    let levels = &v["figures"][0]["series"];
    assert_eq!(levels[0]["name"], "H1");
    assert!(levels[0]["drawn"].as_u64().unwrap() > 500, "{}", levels[0]);
    let pump = &v["figures"][1];
    assert!(
        pump["axes"]["y2"]["ticks"].as_u64().unwrap() >= 2,
        "the inflow axis: {}",
        pump["axes"]
    );
}

#[test]
#[ignore = "needs chromium: apt-get install chromium; cargo test -p tankbench-tests --test report_browser -- --ignored"]
fn campaign_report_renders_every_figure_in_chromium_without_network_or_errors() {
    use diag_node::control::ControllerKind;
    use tankbench::campaign::{CampaignOptions, CampaignPlan, run_campaign_with};
    let tmp = TempDir::new("browser-campaign");
    let dir = tmp.join("campaign");
    let plan = CampaignPlan {
        controllers: vec![ControllerKind::Pi, ControllerKind::Pid],
        leak_pcts: vec![10.0, 22.0],
        other_faults: vec![],
        fault_run_s: 420.0,
        onset_base_s: 250.0,
        onset_jitter_s: 60.0,
        leak_free_run_s: 360.0,
        progress: false,
        ..CampaignPlan::default()
    };
    let opts = CampaignOptions {
        out_dir: dir.clone(),
        seeds: 2,
        leak_free_hours: 0.2,
        threads: 2,
        calibration: None,
        resume: false,
        interrupt: None,
    };
    run_campaign_with(&opts, &plan).expect("the campaign");
    // `bench report DIR` writes the page bench campaign wrote.
    let first = std::fs::read_to_string(dir.join("campaign.html")).unwrap();
    run_timeout(command("bench").arg("report").arg(&dir), T).assert_success("bench report DIR");
    assert_eq!(
        std::fs::read_to_string(dir.join("campaign.html")).unwrap(),
        first
    );
    check_page(
        &dir.join("campaign.html"),
        &["fig-delay", "fig-false-alarms", "fig-sizing"],
    );
}

#[test]
#[ignore = "needs chromium: apt-get install chromium; cargo test -p tankbench-tests --test report_browser -- --ignored"]
fn the_browser_check_sees_a_network_request_and_a_console_error() {
    // The harness can fail: a page that fetches and logs is caught.
    let tmp = TempDir::new("browser-negative");
    let page = tmp.join("bad.html");
    std::fs::write(
        &page,
        "<!DOCTYPE html><html><head><title>x</title></head><body><img src=\"http://127.0.0.1:9/x.png\"/><script>console.error('boom')</script></body></html>",
    )
    .unwrap();
    let mut b = Browser::start().expect("start headless Chromium");
    b.open(&page).unwrap();
    let log = b.log();
    assert!(
        log.requests
            .iter()
            .any(|u| u.starts_with("http://127.0.0.1:9/")),
        "{:?}",
        log.requests
    );
    assert!(
        log.errors.iter().any(|e| e.contains("boom")),
        "{:?}",
        log.errors
    );
}

#[test]
#[ignore = "needs chromium: apt-get install chromium; cargo test -p tankbench-tests --test report_browser -- --ignored"]
fn rig_campaign_report_opens_in_chromium_without_network_or_errors() {
    use tankbench::rig_campaign::{RIG_TUNING_SEED, RigCampaignOptions, RigPlan, run_rig_campaign};
    let tmp = TempDir::new("browser-rig-campaign");
    let dir = tmp.join("rigs");
    run_rig_campaign(&RigCampaignOptions {
        out_dir: dir.clone(),
        rigs: 2,
        plan: RigPlan {
            leak_free_hours: 0.1,
            leak_pcts: vec![10.0],
            ramps: false,
            pump_then_leak: false,
        },
        threads: 0,
        campaign_seed: RIG_TUNING_SEED,
        progress: false,
        resume: false,
        interrupt: None,
    })
    .expect("the rig campaign");
    // `bench report DIR` remakes the page bench campaign --rigs wrote.
    let page = dir.join("rig-campaign.html");
    let first = std::fs::read_to_string(&page).unwrap();
    run_timeout(command("bench").arg("report").arg(&dir), T).assert_success("bench report DIR");
    assert_eq!(std::fs::read_to_string(&page).unwrap(), first);
    // A table page: no figures, nothing fetched, nothing logged.
    let v = check_page(&page, &[]);
    assert!(
        v["title"].as_str().is_some_and(|t| !t.is_empty()),
        "title {}",
        v["title"]
    );
}
