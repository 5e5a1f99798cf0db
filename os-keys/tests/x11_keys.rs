//! Key presses from os-keys arrive at a plain X client (an x11rb window that selects
//! KeyPress/KeyRelease, like xev) under a private Xvfb; every exit path releases.
//! Skips (prints SKIP, passes) where Xvfb cannot be started.

use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::time::Duration;

use os_keys::{Key, KeyMap, KeyboardOptions, KeyboardOutput};
use screen_capture::xvfb::{KeyEvent, TestWindow, Xvfb};

const T: Duration = Duration::from_secs(2);

fn expect(win: &TestWindow, press: bool, keysym: u32) {
    match win.next_key(T).expect("x events") {
        Some(KeyEvent {
            press: p,
            keysym: k,
            ..
        }) if p == press && k == keysym => {}
        other => panic!(
            "expected {} of keysym {keysym:#x}, got {other:?}",
            if press { "press" } else { "release" }
        ),
    }
}

fn expect_none(win: &TestWindow) {
    let e = win.next_key(Duration::from_millis(150)).expect("x events");
    assert!(e.is_none(), "unexpected key event {e:?}");
}

// One test function: the registry is process-wide, so key tests must not run concurrently.
#[test]
fn keys_arrive_at_an_x_client_and_are_always_released() {
    let Some(xvfb) = Xvfb::start_or_skip("keys_arrive_at_an_x_client_and_are_always_released")
    else {
        return;
    };
    let d = xvfb.display();
    let win = TestWindow::create(d, "os-keys test", 0, 0, 200, 100).expect("test window");
    let map = KeyMap::default();
    let sym = |k: Key| map.get(k).keysym;
    let opts = KeyboardOptions {
        display: Some(d.to_string()),
        map,
    };
    let mut out = KeyboardOutput::new(opts.clone()).expect("keyboard output");

    // Every key: press and release.
    for key in Key::ALL {
        out.set_held(key.bit()).expect("press");
        expect(&win, true, sym(key));
        assert_eq!(out.held(), key.bit());
        out.set_held(0).expect("release");
        expect(&win, false, sym(key));
    }

    // Only transitions are sent; releases come before presses.
    out.set_held(Key::W.bit()).expect("w");
    expect(&win, true, sym(Key::W));
    out.set_held(Key::W.bit()).expect("w again");
    expect_none(&win);
    out.set_held(Key::W.bit() | Key::A.bit()).expect("w+a");
    expect(&win, true, sym(Key::A));
    out.set_held(Key::D.bit()).expect("d");
    expect(&win, false, sym(Key::W));
    expect(&win, false, sym(Key::A));
    expect(&win, true, sym(Key::D));
    assert!(out.set_held(1 << 7).is_err(), "unknown bits are refused");

    // release_all.
    out.release_all().expect("release all");
    expect(&win, false, sym(Key::D));
    assert_eq!(out.held(), 0);

    // Drop releases.
    out.set_held(Key::S.bit() | Key::Space.bit())
        .expect("s+space");
    expect(&win, true, sym(Key::S));
    expect(&win, true, sym(Key::Space));
    drop(out);
    expect(&win, false, sym(Key::S));
    expect(&win, false, sym(Key::Space));

    // The process-wide registry reaches an output nobody drops (leaked), and a panic hook uses it.
    let mut leaked = KeyboardOutput::new(opts.clone()).expect("second output");
    leaked.set_held(Key::W.bit()).expect("w");
    expect(&win, true, sym(Key::W));
    std::mem::forget(leaked);
    os_keys::install_panic_hook();
    let panicked = std::thread::spawn(|| panic!("deliberate panic to test the hook")).join();
    assert!(panicked.is_err());
    expect(&win, false, sym(Key::W));
    assert_eq!(os_keys::release_all_registered(), 0, "nothing left held");

    // Another process: SIGTERM releases; after SIGKILL, `os-keys release` does.
    let bin = env!("CARGO_BIN_EXE_os-keys");
    // Started as a script's background job is: SIGINT ignored, inherited (the handler must
    // still be installed).
    let mut hold = Command::new(bin);
    hold.args(["--display", d, "hold", "a", "--seconds", "30"])
        .stdout(Stdio::null());
    // SAFETY: only async-signal-safe signal(2) between fork and exec.
    unsafe {
        hold.pre_exec(|| {
            libc::signal(libc::SIGINT, libc::SIG_IGN);
            Ok(())
        });
    }
    let mut child = hold.spawn().expect("os-keys hold");
    expect(&win, true, sym(Key::A));
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    expect(&win, false, sym(Key::A));
    let status = child.wait().expect("wait");
    assert!(!status.success(), "exit status after SIGTERM: {status}");

    let mut child = Command::new(bin)
        .args(["--display", d, "hold", "d", "--seconds", "30"])
        .stdout(Stdio::null())
        .spawn()
        .expect("os-keys hold");
    expect(&win, true, sym(Key::D));
    child.kill().expect("SIGKILL");
    let _ = child.wait();
    expect_none(&win); // SIGKILL cannot be caught: D stays down in the server...
    let status = Command::new(bin)
        .args(["--display", d, "release"])
        .status()
        .expect("os-keys release");
    assert!(status.success());
    // ...until the emergency release, which releases every mapped key.
    let mut released = Vec::new();
    while let Some(e) = win.next_key(Duration::from_millis(300)).expect("x events") {
        assert!(!e.press, "{e:?}");
        released.push(e.keysym);
    }
    assert!(released.contains(&sym(Key::D)), "released {released:x?}");
}
