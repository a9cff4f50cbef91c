//! The emulator's side of the E2E protection (tankbench_dbc::e2e) on the bundled bus: its
//! sensor frames carry a CRC and counter the diag node accepts, a corrupted or repeated pump
//! command is not applied, and PlantE2E reports the counts.

use plant_emulator::faults::FaultSchedule;
use plant_emulator::model::PlantParams;
use plant_emulator::node::{EmulatorBus, EmulatorConfig, EmulatorNode};
use plant_emulator::sensors::SensorParams;
use tankbench_dbc::e2e::{E2eCounts, E2eReceiver, E2eVerdict};
use tankbench_dbc::generic::Database;
use tankbench_dbc::msg::{PlantE2E, PlantInflow, PlantLevels, PumpCmd};
use tankbench_dbc::roles::{ResolvedRoles, RoleBindings};
use tankbench_dbc::{CanFrame, Node};

fn roles() -> ResolvedRoles {
    ResolvedRoles::resolve(&Database::bundled(), &RoleBindings::default()).unwrap()
}

fn emulator() -> EmulatorNode {
    EmulatorNode::new(
        PlantParams::default(),
        SensorParams::default(),
        FaultSchedule::empty(),
        EmulatorConfig::default(),
        1,
        0,
        EmulatorBus {
            roles: roles(),
            extras: true,
        },
    )
    .unwrap()
}

fn command(pct: f64, seq: u8) -> CanFrame {
    let mut f = PumpCmd {
        pump_cmd_pct: pct,
        cmd_seq: seq,
        ..PumpCmd::default()
    }
    .encode();
    roles().cmd_e2e.unwrap().protect(&mut f.data);
    f
}

#[test]
fn sensor_frames_carry_a_crc_and_a_counter_in_sequence() {
    let r = roles();
    let mut e = emulator();
    let mut levels = E2eReceiver::new(r.level_e2e.clone().unwrap());
    let mut inflow = E2eReceiver::new(r.flow_e2e.clone().unwrap());
    let mut tx = Vec::new();
    for k in 0..300u64 {
        let t = k * 100_000_000;
        e.on_frame(t, &command(40.0, k as u8), &mut tx);
        e.poll(t, &mut tx);
    }
    let mut n = 0;
    for f in &tx {
        match f.id {
            PlantLevels::ID => assert_eq!(levels.check(f), E2eVerdict::Ok { lost: 0 }),
            PlantInflow::ID => {
                assert_eq!(f.dlc, 5);
                assert_eq!(inflow.check(f), E2eVerdict::Ok { lost: 0 })
            }
            _ => continue,
        }
        n += 1;
    }
    assert_eq!(n, 600);
}

#[test]
fn a_corrupted_or_repeated_pump_command_is_not_applied_and_is_counted() {
    let mut e = emulator();
    let mut tx = Vec::new();
    e.on_frame(1_000_000, &command(80.0, 0), &mut tx);
    assert_eq!(e.counters().pump_cmds, 1);
    // 80 % with one bit flipped in the command value: dropped.
    let mut bad = command(80.0, 1);
    bad.data[1] ^= 0x04;
    e.on_frame(2_000_000, &bad, &mut tx);
    // The same counter again (a duplicate): dropped.
    e.on_frame(3_000_000, &command(10.0, 0), &mut tx);
    assert_eq!(e.counters().pump_cmds, 1);
    // Two commands lost in between, then a good one.
    e.on_frame(4_000_000, &command(20.0, 3), &mut tx);
    assert_eq!(e.counters().pump_cmds, 2);
    assert_eq!(
        e.counters().cmd_e2e,
        E2eCounts {
            ok: 2,
            lost: 2,
            repeated: 1,
            crc_errors: 1
        }
    );
    // The watchdog counts from the last good command: rejected frames do not feed it.
    for k in 0..4u64 {
        e.on_frame(100_000_000 * (k + 1), &bad, &mut tx);
    }
    e.poll(4_000_000 + 500_000_000, &mut tx);
    assert!(e.watchdog_tripped());
    // PlantE2E with the counts on the next slow tick.
    tx.clear();
    e.poll(1_000_000_000, &mut tx);
    let c = tx
        .iter()
        .find(|f| f.id == PlantE2E::ID)
        .map(|f| PlantE2E::decode(f).unwrap())
        .expect("PlantE2E with the heartbeat");
    assert_eq!(
        (
            c.e2e_ok_frames,
            c.e2e_lost_frames,
            c.e2e_repeated_frames,
            c.e2e_crc_errors
        ),
        (2, 2, 1, 5)
    );
}
