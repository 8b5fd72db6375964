"""`splineformer robot status|jog|zero|configure`: check, zero and configure a real GRBL robot on a serial port.

`robot zero` makes the current position the origin ("wire at the access") on the board itself: GRBL's G54 work
offset, written with `G10 L20 P1 X0 Y0` (kept in the board's EEPROM across resets and power cycles, unlike G92).
The console still treats the position as unknown after every connect (an Uno resets when its port opens, and
the robot may have been moved meanwhile): there the operator sets the origin with "Set origin (wire at the
access)", which writes the same G54 offset.
"""

from __future__ import annotations

import argparse
import json
import math

from common.errors import CommandError


def register(subparsers: argparse._SubParsersAction) -> None:
    robot = subparsers.add_parser(
        "robot", help="check, zero and configure a real GRBL robot (status, jog, zero, configure)"
    )
    commands = robot.add_subparsers(dest="robot_command", metavar="ACTION")
    commands.required = True

    status = commands.add_parser("status", help="show banner, settings and state of the GRBL board")
    _port_argument(status)
    status.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    status.set_defaults(handler=_status)

    jog = commands.add_parser("jog", help="jog by a relative amount and wait until the robot is idle")
    _port_argument(jog)
    jog.add_argument("--advance-mm", type=float, default=0.0, help="translation in mm (positive = advance)")
    jog.add_argument("--rotate-deg", type=float, default=0.0, help="rotation in degrees")
    jog.add_argument(
        "--unlock", action="store_true", help="send $X first if GRBL is in alarm (operator decision)"
    )
    jog.add_argument(
        "--no-check", action="store_true", help="jog even if the $$ settings differ from the config"
    )
    jog.add_argument("--json", action="store_true", help="print the final state as JSON")
    jog.set_defaults(handler=_jog)

    zero = commands.add_parser(
        "zero", help="set the current position as the origin (wire at the access): G10 L20 P1 X0 Y0 on the board"
    )
    _port_argument(zero)
    zero.add_argument(
        "--no-check", action="store_true", help="zero even if the $$ settings differ from the config"
    )
    zero.add_argument("--json", action="store_true", help="print the final state as JSON")
    zero.set_defaults(handler=_zero)

    configure = commands.add_parser(
        "configure", help="write the recommended GRBL settings for the reference build"
    )
    _port_argument(configure)
    configure.add_argument("--dry-run", action="store_true", help="show what would be written, write nothing")
    configure.set_defaults(handler=_configure)


def _port_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True, help="serial device of the GRBL board, e.g. /dev/ttyACM0")
    parser.add_argument(
        "--connect-timeout-s", type=float, default=5.0, help="wait this long for the GRBL banner (default 5)"
    )


def _connect(args: argparse.Namespace, *, check: bool, **config: float):
    from hardware.grbl.config import GrblConfig
    from hardware.grbl.driver import GrblRobot

    if not (math.isfinite(args.connect_timeout_s) and args.connect_timeout_s > 0):
        raise CommandError(f"--connect-timeout-s must be a positive number, got {args.connect_timeout_s}")
    robot = GrblRobot(
        args.port, GrblConfig(banner_timeout_s=args.connect_timeout_s, **config), check_settings=check
    )
    robot.connect()
    return robot


def _status_record(robot) -> dict:
    status = robot.status()
    position = robot.machine_position()
    mismatches = robot.config.mismatches(robot.settings)
    return {
        "port": robot.port,
        "banner": robot.banner,
        "state": status.state,
        # GRBL machine position: X in mm, Y in degrees (relative to where GRBL last reset).
        "advance_mm": None if position is None else position[0],
        "rotate_deg": None if position is None else position[1],
        "position_known": status.position_known,
        # Work position: relative to the board's G54 origin (`robot zero`); trustworthy only if the robot was
        # neither reset nor moved by hand since it was set.
        "work_advance_mm": None if robot.work_position() is None else robot.work_position()[0],
        "work_rotate_deg": None if robot.work_position() is None else robot.work_position()[1],
        "alarm": status.alarm,
        "messages": list(robot.messages),
        "settings": {f"${number}": value for number, value in sorted(robot.settings.items())},
        "settings_ok": not mismatches,
        "settings_mismatch": mismatches,
    }


def _status(args: argparse.Namespace) -> int:
    from hardware.grbl.protocol import SETTING_NAMES, format_number

    robot = _connect(args, check=False)
    try:
        record = _status_record(robot)
    finally:
        robot.disconnect()
    if args.json:
        print(json.dumps(record))
        return 0
    print(f"port      {record['port']}")
    print(f"firmware  {record['banner']}")
    print(f"state     {record['state']}" + (f"  alarm: {record['alarm']}" if record["alarm"] else ""))
    print(
        f"position  X {_fmt(record['advance_mm'])} mm, Y {_fmt(record['rotate_deg'])} deg (machine, not referenced)"
    )
    if record["work_advance_mm"] is not None:
        print(
            f"origin    X {_fmt(record['work_advance_mm'])} mm, Y {_fmt(record['work_rotate_deg'])} deg from the "
            "board's origin (G54, set by `robot zero`)"
        )
    for message in record["messages"]:
        print(f"message   {message}")
    print("settings")
    required = robot.config.required_settings()
    for name, value in record["settings"].items():
        number = int(name[1:])
        note = ""
        if number in required and abs(value - required[number]) > 0.0006 + 0.002 * abs(required[number]):
            note = f"   <-- expected {format_number(required[number])}"
        shown = str(int(value)) if float(value).is_integer() else format_number(value)
        print(f"  {name:>5} = {shown:>10}  {SETTING_NAMES.get(number, '')}{note}")
    if record["settings_mismatch"]:
        print("settings differ from the reference build: run `splineformer robot configure --port PORT`")
    else:
        print("settings match the reference build")
    return 0


def _fmt(value: float | None) -> str:
    return "?" if value is None else f"{value:.3f}"


def _jog(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.advance_mm) and math.isfinite(args.rotate_deg)):
        raise CommandError("--advance-mm and --rotate-deg must be finite numbers")
    # One explicit jog may be long: let the whole of it wait on the host (the pacing still bounds GRBL's queue).
    backlog = {
        "max_backlog_mm": max(4.0, abs(args.advance_mm)),
        "max_backlog_deg": max(30.0, abs(args.rotate_deg)),
    }
    robot = _connect(args, check=not args.no_check, **backlog)
    try:
        if robot.status().alarm:
            if not args.unlock:
                raise CommandError(
                    f"robot in alarm ({robot.status().alarm}); check the robot, then rerun with --unlock"
                )
            robot.unlock()
        start = robot.machine_position()
        robot.move(args.advance_mm, args.rotate_deg)
        feed_mm_s = robot.config.jog_feed_mm_min / 60.0
        feed_deg_s = robot.config.jog_feed_deg_min / 60.0
        budget_s = 5.0 + 3.0 * (abs(args.advance_mm) / feed_mm_s + abs(args.rotate_deg) / feed_deg_s)
        try:
            robot.wait_idle(timeout=budget_s)
        except KeyboardInterrupt:
            robot.stop()
            raise
        end = robot.machine_position()
        record = _status_record(robot)
        record["moved_advance_mm"] = end[0] - start[0]
        record["moved_rotate_deg"] = end[1] - start[1]
    finally:
        robot.disconnect()
    return _report(args, record, f"moved X {record['moved_advance_mm']:+.3f} mm, Y {record['moved_rotate_deg']:+.3f} "
                   f"deg; state {record['state']}, machine position X {_fmt(record['advance_mm'])} mm, "
                   f"Y {_fmt(record['rotate_deg'])} deg")


def _report(args: argparse.Namespace, record: dict, text: str) -> int:
    """Print the command's record as one JSON line (--json) or as `text`."""
    print(json.dumps(record) if args.json else text)
    return 0


def _zero(args: argparse.Namespace) -> int:
    robot = _connect(args, check=not args.no_check)
    try:
        alarm = robot.status().alarm
        if alarm:
            raise CommandError(
                f"robot in alarm ({alarm}); check the robot, unlock it (`robot jog --unlock`), then zero it"
            )
        robot.set_origin()
        record = _status_record(robot)
        record["origin_machine_mm"], record["origin_machine_deg"] = robot.machine_position()
    finally:
        robot.disconnect()
    return _report(args, record, f"origin set (wire at the access): machine X {_fmt(record['origin_machine_mm'])} mm, "
                   f"Y {_fmt(record['origin_machine_deg'])} deg is now 0 mm, 0 deg (G54 on the board)")


def _configure(args: argparse.Namespace) -> int:
    from hardware.grbl.config import settings_close
    from hardware.grbl.protocol import SETTING_NAMES, format_number, setting_line

    robot = _connect(args, check=False)
    try:
        wanted = robot.config.recommended_settings()
        changes = [
            (number, value)
            for number, value in wanted.items()
            if robot.settings.get(number) is None or not settings_close(robot.settings[number], value, 1e-4)
        ]
        if not changes:
            print("all recommended settings are already in place")
            return 0
        for number, value in changes:
            old = robot.settings.get(number)
            label = SETTING_NAMES.get(number, "")
            before = "unset" if old is None else format_number(old)
            print(
                f"{'would write' if args.dry_run else 'writing'} {setting_line(number, value):<14} (was {before}) {label}"
            )
            if not args.dry_run:
                robot.write_setting(number, value)  # one at a time: each waits for its ok (EEPROM write)
        if args.dry_run:
            return 0
        settings = robot.read_settings()
        problems = robot.config.mismatches(settings)
        if problems:
            raise CommandError("settings did not take: " + ", ".join(problems))
        print(f"wrote {len(changes)} settings; the board now matches the reference build")
    finally:
        robot.disconnect()
    return 0
