//! The diag node's E2E intake (tankbench_dbc::e2e) on the bundled bus: corrupted and repeated
//! sensor frames never reach the controller or the diagnosis, lost ones are counted, the
//! counts go out in DiagE2E, and the pump command carries a CRC the emulator can check.

use diag_node::DiagNode;
use diag_node::config::DiagNodeConfig;
use diag_node::control::{ControllerConfig, ControllerKind};
use diag_node::diagnosis::Calibration;
use tankbench_dbc::e2e::{E2eCounts, E2eReceiver};
use tankbench_dbc::generic::Database;
use tankbench_dbc::msg::{DiagE2E, PlantInflow, PlantLevels, PumpCmd};
use tankbench_dbc::roles::{ResolvedRoles, RoleBindings};
use tankbench_dbc::{CanFrame, Node};

const PERIOD_NS: u64 = 100_000_000;

fn node(roles: RoleBindings) -> DiagNode {
    let mut cfg = DiagNodeConfig::new(ControllerConfig::new(ControllerKind::Pi, 30.0));
    cfg.roles = roles;
    DiagNode::new(cfg, Database::bundled(), Calibration::bundled(), 0).unwrap()
}

fn roles() -> ResolvedRoles {
    ResolvedRoles::resolve(&Database::bundled(), &RoleBindings::default()).unwrap()
}

/// The two sensor frames of sample `k` (a slow fill towards the setpoint), protected.
fn sample(r: &ResolvedRoles, k: u64) -> [CanFrame; 2] {
    let t = k as f64 * 0.1;
    let h1 = (10.0 + 0.2 * t).min(30.0);
    let mut l = PlantLevels {
        h1_cm: h1,
        h2_cm: h1 / 2.0,
        level_seq: k as u8,
        ..PlantLevels::default()
    }
    .encode();
    r.level_e2e.as_ref().unwrap().protect(&mut l.data);
    let mut f = PlantInflow {
        qi_cm3s: 40.0,
        flow_seq: k as u8,
        ..PlantInflow::default()
    }
    .encode();
    r.flow_e2e.as_ref().unwrap().protect(&mut f.data);
    [l, f]
}

/// Runs a node over `n` samples; `deliver(k, frames)` says which frames of sample `k` reach it,
/// in order. Returns every frame the node sent.
fn run(
    node: &mut DiagNode,
    n: u64,
    mut deliver: impl FnMut(u64, &[CanFrame; 2]) -> Vec<CanFrame>,
) -> Vec<(u64, CanFrame)> {
    let r = roles();
    let mut out = Vec::new();
    let mut tx = Vec::new();
    for k in 0..n {
        let t = k * PERIOD_NS;
        node.poll(t, &mut tx);
        for f in deliver(k, &sample(&r, k)) {
            node.on_frame(t, &f, &mut tx);
        }
        out.extend(tx.drain(..).map(|f| (t, f)));
    }
    out
}

#[test]
fn corrupted_and_repeated_sensor_frames_never_reach_the_controller_or_the_diagnosis() {
    let clean = run(&mut node(RoleBindings::default()), 900, |_, s| s.to_vec());
    let mut noisy_node = node(RoleBindings::default());
    let noisy = run(&mut noisy_node, 900, |k, s| {
        // A corrupted copy first (H1 read as ~0 cm: the PI would pump flat out), then the good
        // frames, then duplicates of them: only the good ones may count.
        let mut bad = s[0];
        bad.data[1] ^= 0x0B;
        let mut bad_q = s[1];
        bad_q.data[0] ^= 0x01;
        let mut v = vec![bad, bad_q];
        v.extend_from_slice(s);
        if k % 3 == 0 {
            v.extend_from_slice(s);
        }
        v
    });
    let not_e2e = |v: &[(u64, CanFrame)]| -> Vec<(u64, CanFrame)> {
        v.iter()
            .filter(|(_, f)| f.id != DiagE2E::ID)
            .copied()
            .collect()
    };
    assert_eq!(
        not_e2e(&noisy),
        not_e2e(&clean),
        "pump commands and status must not see the rejected frames"
    );
    let c = noisy_node.counters().sensor_e2e;
    assert_eq!(
        c,
        E2eCounts {
            ok: 1800,
            lost: 0,
            repeated: 2 * 300,
            crc_errors: 1800
        }
    );
    assert_eq!(noisy_node.counters().bad_dlc_frames, 0);
    // The next slow tick publishes the counts.
    let mut tx = Vec::new();
    noisy_node.poll(900 * PERIOD_NS + 1_000_000_000, &mut tx);
    let e = tx
        .iter()
        .find(|f| f.id == DiagE2E::ID)
        .map(|f| DiagE2E::decode(f).unwrap())
        .expect("DiagE2E sent");
    assert_eq!(
        (
            e.e2e_ok_frames,
            e.e2e_lost_frames,
            e.e2e_repeated_frames,
            e.e2e_crc_errors
        ),
        (1800, 0, 600, 1800)
    );
}

#[test]
fn lost_sensor_frames_are_counted_and_the_loop_runs_on_the_others() {
    let mut n = node(RoleBindings::default());
    let mut dropped = 0;
    let out = run(&mut n, 600, |k, s| {
        // Every fifth sample's levels and every seventh's inflow are lost.
        let mut v = Vec::new();
        if k % 5 != 2 {
            v.push(s[0]);
        } else {
            dropped += 1;
        }
        if k % 7 != 3 {
            v.push(s[1]);
        } else {
            dropped += 1;
        }
        v
    });
    let c = n.counters().sensor_e2e;
    // Only gaps before the last frame of each message can be seen.
    assert_eq!(c.lost, dropped, "{c:?}");
    assert_eq!(c.repeated + c.crc_errors, 0);
    let cmds = out.iter().filter(|(_, f)| f.id == PumpCmd::ID).count();
    assert_eq!(cmds, 600 - 120, "one command per level frame");
    assert_eq!(n.counters().sensor_timeouts, 0);
}

#[test]
fn the_pump_command_carries_a_crc_and_a_counter_the_emulator_accepts() {
    let r = roles();
    let out = run(&mut node(RoleBindings::default()), 300, |_, s| s.to_vec());
    let mut rx = E2eReceiver::new(r.cmd_e2e.clone().unwrap());
    let mut n = 0;
    for (_, f) in out.iter().filter(|(_, f)| f.id == PumpCmd::ID) {
        assert_eq!(f.dlc, 5);
        assert_eq!(rx.check(f), tankbench_dbc::e2e::E2eVerdict::Ok { lost: 0 });
        n += 1;
    }
    assert!(n >= 290, "{n}");
}

#[test]
fn an_unprotected_rig_takes_sensor_frames_without_a_crc() {
    let unprotected = RoleBindings {
        level_crc: None,
        flow_crc: None,
        cmd_crc: None,
        ..RoleBindings::default()
    };
    let mut n = node(unprotected);
    let out = run(&mut n, 100, |_, s| {
        let mut v = s.to_vec();
        for f in &mut v {
            f.data[f.dlc as usize - 1] ^= 0xFF; // no CRC is checked
        }
        v
    });
    assert_eq!(n.counters().sensor_e2e, E2eCounts::default());
    assert_eq!(out.iter().filter(|(_, f)| f.id == PumpCmd::ID).count(), 100);
    assert!(
        out.iter().all(|(_, f)| f.id != DiagE2E::ID),
        "no DiagE2E without a protected message"
    );
}
