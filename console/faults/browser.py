"""A controlling (or watching) browser in its own process, so that the fault suite can kill it outright.

    python -m console.faults.browser URL [--origin O] [--drive teleop|autonomy|none] [--flood HZ]

It speaks viser's protocol directly (console.viser_wire). Lines on stdin: "stop" clicks STOP and prints
"pressed <monotonic s>"; "quit" leaves. It prints "ready" once it drives (or floods).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import threading
import time

from console.viser_wire import ViserWireClient

JOG_HZ = 20.0  # as the console's hold-to-jog buttons
MODE_BUTTONS = {"teleop": "TELEOP", "autonomy": "AUTONOMOUS"}
FLOOD_LABELS = ("TELEOP", "AUTONOMOUS", "IDLE (hold still)", "Reset stop", "Take control", "Advance")


def _hold(client: ViserWireClient, label: str, hz: float, done: threading.Event) -> None:
    while not done.wait(1.0 / hz):
        if client.closed_reason is not None:
            return
        client.hold(label, hz)


def _flood(client: ViserWireClient, hz: float, done: threading.Event) -> None:
    for label in itertools.cycle(FLOOD_LABELS):
        if done.wait(1.0 / hz) or client.closed_reason is not None:
            return
        if label == "Advance":
            client.hold(label, JOG_HZ)
        else:
            client.click(label)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("url")
    parser.add_argument("--origin", default=None)
    parser.add_argument("--drive", choices=("teleop", "autonomy", "none"), default="none")
    parser.add_argument("--flood", type=float, default=0.0, help="clicks per second on every control button")
    args = parser.parse_args(argv)
    client = ViserWireClient(args.url, origin=args.origin)
    client.uuid("Advance", timeout_s=30.0)  # the page is there
    done = threading.Event()
    if args.drive == "teleop":
        client.click(MODE_BUTTONS["teleop"])
        threading.Thread(target=_hold, args=(client, "Advance", JOG_HZ, done), daemon=True).start()
    elif args.drive == "autonomy":
        client.click(MODE_BUTTONS["autonomy"])
    if args.flood > 0:
        threading.Thread(target=_flood, args=(client, args.flood, done), daemon=True).start()
    print("ready", flush=True)
    for line in sys.stdin:
        command = line.strip()
        if command == "stop":
            pressed_s = time.monotonic()  # CLOCK_MONOTONIC: the same clock in every process of this machine
            client.click("STOP")
            print(f"pressed {pressed_s:.6f}", flush=True)
        elif command in MODE_BUTTONS:  # again: the first click may have come before the console could take it
            client.click(MODE_BUTTONS[command])
            print("ok", flush=True)
        elif command == "quit":
            break
    done.set()
    client.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
