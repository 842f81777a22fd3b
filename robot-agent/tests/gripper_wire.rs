//! The gripper simulator from the wire up: Modbus TCP frames built by hand (MBAP header,
//! function 16 writes and function 4 reads) over a plain `TcpStream`.

mod modbus_raw;

use grasp_agent::gripper::RobotiqModel;
use modbus_raw::{Raw, start};

fn g_sta(status: [u8; 6]) -> u8 {
    (status[0] >> 4) & 0b11
}

fn g_obj(status: [u8; 6]) -> u8 {
    status[0] >> 6
}

#[tokio::test]
async fn activation_then_a_close_on_an_object_in_raw_frames() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    assert_eq!(g_sta(raw.status().await), 0, "reset at power-up");

    // Write zeros, then rACT: the response echoes address and count.
    assert_eq!(raw.write(0, &[0, 0, 0]).await, [0x10, 0, 0, 0, 3]);
    assert_eq!(raw.write(0, &[0x0100, 0, 0]).await, [0x10, 0, 0, 0, 3]);
    assert_eq!(g_sta(raw.status().await), 1, "activating");
    let active = raw.status_until(|s| g_sta(s) == 3).await;
    assert_eq!(active[0] & 1, 1, "gACT");

    // An object 40 mm wide; close fully (rPR 255) at full speed and force.
    sim.set_object_width_m(Some(0.040));
    raw.write(0, &[0x0900, 0x00FF, 0xFFFF]).await;
    let moving = raw.status().await;
    assert_eq!(g_obj(moving), 0, "moving: {moving:?}");
    assert_eq!(moving[3], 0xFF, "gPR echoes rPR");
    let held = raw.status_until(|s| g_obj(s) != 0).await;
    assert_eq!(g_obj(held), 2, "contact while closing: {held:?}");
    let expected = RobotiqModel::TWO_F_85.position_of_width(0.040).unwrap();
    assert!(
        held[4].abs_diff(expected) <= 1,
        "gPO {} at the object, {expected} expected",
        held[4]
    );
    assert!(held[5] > 0, "a held object draws current");
}

#[tokio::test]
async fn addresses_outside_the_blocks_are_modbus_exceptions() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    // Illegal data address (0x02): reads past the status block, writes past the command block.
    assert_eq!(raw.read(1, 3).await, [0x84, 0x02]);
    assert_eq!(raw.read(0x07D0, 3).await, [0x84, 0x02]);
    assert_eq!(raw.write(2, &[0, 0]).await, [0x90, 0x02]);
    assert_eq!(raw.write(100, &[0]).await, [0x90, 0x02]);
    // Illegal function (0x01): coils are not part of the map.
    assert_eq!(raw.call(&[0x01, 0, 0, 0, 1]).await, [0x81, 0x01]);
    // The connection still serves.
    assert_eq!(raw.read(1, 2).await[..2], [0x04, 4]);
}

#[tokio::test]
async fn go_before_activation_is_a_fault() {
    let sim = start(0.1).await;
    let mut raw = Raw::connect(&sim).await;
    raw.write(0, &[0x0800, 0x00FF, 0xFFFF]).await;
    assert_eq!(raw.status().await[2], 0x07, "gFLT: activation bit first");
}
