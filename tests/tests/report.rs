//! `bench report` end to end: the CLI writes one self-contained page for a session
//! directory, a recording or a campaign directory; bad input exits 2 naming the file; a cut
//! recording is reported up to the cut with a warning. (The pages in a real browser:
//! tests/tests/report_browser.rs.)

use std::time::Duration;

use tankbench_tests::{TempDir, bench_run, command, run_timeout, write_scenario};

const T: Duration = Duration::from_secs(120);

const SCENARIO: &str = "name = \"report-e2e\"\nduration_s = 600\nseed = 4\n[controller]\nkind = \"pid\"\nsetpoint_cm = 30\n[[fault]]\nkind = \"leak\"\nat_s = 350\narea_cm2 = 0.015\n";

fn session(tmp: &TempDir) -> std::path::PathBuf {
    let sc = write_scenario(tmp, "s.toml", SCENARIO);
    let out = tmp.join("run");
    bench_run(&sc, &out, &[], T).assert_success("bench run");
    out
}

fn report(args: &[&str]) -> tankbench_tests::Output {
    run_timeout(command("bench").arg("report").args(args), T)
}

fn assert_self_contained(html: &str) {
    assert!(html.starts_with("<!DOCTYPE html>"));
    for bad in [
        "http://", "https://", "<script", "<link", "<img", "src=", "href=",
    ] {
        assert!(!html.contains(bad), "the page contains {bad}");
    }
    assert!(html.trim_end().ends_with("</html>"));
}

#[test]
fn bench_report_writes_one_self_contained_page_for_a_session_directory_and_for_its_recording() {
    let tmp = TempDir::new("report-session");
    let dir = session(&tmp);
    let o = report(&[dir.to_str().unwrap()]);
    o.assert_success("bench report DIR");
    let page = dir.join("report.html");
    assert!(
        o.stdout.contains(&page.display().to_string()),
        "{}",
        o.stdout
    );
    let html = std::fs::read_to_string(&page).unwrap();
    assert_self_contained(&html);
    assert!(
        html.contains("Summary from"),
        "the directory's summary.json is not shown"
    );
    for fig in [
        "fig-levels",
        "fig-pump",
        "fig-residual",
        "fig-cusum",
        "fig-rls",
        "fig-leak",
        "fig-timeline",
    ] {
        assert!(html.contains(&format!("id=\"{fig}\"")), "no {fig}");
    }
    // A bare recording: the summary comes from the scorer over its frames.
    let out = tmp.join("bare.html");
    let o = report(&[
        dir.join("session.mcap").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    o.assert_success("bench report FILE.mcap");
    let bare = std::fs::read_to_string(&out).unwrap();
    assert_self_contained(&bare);
    assert!(bare.contains("computed from the recording"));
    // A replay's summary beside the recorded figures.
    let replay = tmp.join("replay.json");
    run_timeout(
        command("bench")
            .arg("replay")
            .arg(dir.join("session.mcap"))
            .arg("--out")
            .arg(&replay),
        T,
    )
    .assert_success("bench replay");
    let out = tmp.join("replayed.html");
    let o = report(&[
        dir.to_str().unwrap(),
        "--summary",
        replay.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    o.assert_success("bench report --summary");
    let replayed = std::fs::read_to_string(&out).unwrap();
    assert!(replayed.contains("replay.json") && replayed.contains("mode replay-lockstep"));
    // The default name beside a recording.
    let o = report(&[dir.join("session.mcap").to_str().unwrap()]);
    o.assert_success("bench report FILE.mcap");
    assert!(dir.join("session.html").is_file());
}

#[test]
fn bench_report_exits_2_on_bad_input_and_names_the_file() {
    let tmp = TempDir::new("report-bad");
    let check = |args: &[&str], must: &str| {
        let o = report(args);
        assert_eq!(
            o.code(),
            Some(2),
            "{args:?}: exit {:?}\n{}",
            o.code(),
            o.stderr
        );
        assert!(
            o.stderr.contains(must),
            "{args:?}: stderr does not name {must}:\n{}",
            o.stderr
        );
    };
    let missing = tmp.join("nothing-here");
    check(&[missing.to_str().unwrap()], "nothing-here");
    check(
        &[tmp.path().to_str().unwrap()],
        "neither a session directory",
    );
    let txt = tmp.join("notes.mcap");
    std::fs::write(&txt, "not an mcap file").unwrap();
    check(&[txt.to_str().unwrap()], "notes.mcap");
    let camp = tmp.join("camp");
    std::fs::create_dir_all(&camp).unwrap();
    std::fs::write(camp.join("campaign.csv"), "a,b\n1,2\n").unwrap();
    check(&[camp.to_str().unwrap()], "campaign.csv");
    let dir = session(&tmp);
    let bad = tmp.join("bad-summary.json");
    std::fs::write(&bad, "[1, 2").unwrap();
    let out = tmp.join("never.html");
    check(
        &[
            dir.to_str().unwrap(),
            "--summary",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        "bad-summary.json",
    );
    assert!(!out.exists(), "a page was written for bad input");
}

#[test]
fn bench_report_of_a_cut_recording_warns_and_reports_the_frames_before_the_cut() {
    let tmp = TempDir::new("report-cut");
    let dir = session(&tmp);
    let bytes = std::fs::read(dir.join("session.mcap")).unwrap();
    let cut = tmp.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = report(&[cut.to_str().unwrap()]);
    o.assert_success("bench report of a cut recording");
    assert!(o.stderr.contains("truncated"), "no warning:\n{}", o.stderr);
    let html = std::fs::read_to_string(tmp.join("cut.html")).unwrap();
    assert!(html.contains("The recording is incomplete"));
}
