"""``fringescan devices`` (every driver, its library, what it sees) and ``fringescan rig``.

``devices`` lists the drivers of the ``fringescan.devices`` entry-point group
by kind, whether each one's library is installed (and the extra that installs
it), and the devices it can see now: serial numbers, screens, ports.
``rig check RIG`` validates a rig file and opens its devices once;
``rig new RIG`` writes a rig file from the devices detected now.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _fail(msg: str) -> int:
    print(f"fringescan: error: {msg}", file=sys.stderr)
    return 2


def cmd_devices(args: argparse.Namespace) -> int:
    from fringescan.devices.registry import KINDS, discover_drivers

    reg = discover_drivers()
    statuses = reg.status(detect=not args.no_detect)
    if args.json:
        print(json.dumps([{"kind": s.kind, "driver": s.name, "available": s.available,
                           "why": s.why, "summary": s.summary, "detect_error": s.detect_error,
                           "devices": [{"id": d.id, "description": d.description,
                                        "details": d.details} for d in s.devices]}
                          for s in statuses], indent=1))
        return 0
    for kind in KINDS:
        print(f"{kind}s:")
        for s in (s for s in statuses if s.kind == kind):
            state = "available" if s.available else "not available"
            print(f"  {s.name:<17} {state:<13} {s.summary}")
            if not s.available:
                print(f"  {'':<17} {s.why}")
            if s.detect_error:
                print(f"  {'':<17} detection failed: {s.detect_error}")
            for d in s.devices:
                extra = ", ".join(f"{k} {v}" for k, v in d.details.items())
                print(f"  {'':<17} - {d.id}: {d.description}" + (f" ({extra})" if extra else ""))
            if s.available and not s.devices and not args.no_detect and not s.detect_error:
                print(f"  {'':<17} (no device found now)")
            if args.settings:
                cls = reg.get(kind, s.name)
                for st in cls.settings:
                    print(f"  {'':<19} {st.describe()}")
    for origin, msg in reg.errors:
        print(f"skipped driver plugin '{origin}': {msg}", file=sys.stderr)
    return 0


def cmd_rig_check(args: argparse.Namespace) -> int:
    from fringescan.devices.manual import console_prompt
    from fringescan.devices.rig import build_rig, load_rig_file

    spec = load_rig_file(args.rig)
    rig = build_rig(spec, path=args.rig, prompt=console_prompt)
    print(f"{args.rig}: valid rig file '{rig.name}'")
    if args.no_open:
        return 0
    with rig:
        cam, proj, tt = rig.camera, rig.projector, rig.turntable
        print(f"  camera    {cam.driver_name}: {cam.resolution[0]}x{cam.resolution[1]}, "
              f"{cam.bit_depth}-bit, exposure {cam.exposure_ms:g} ms, trigger {cam.trigger_mode}")
        print(f"  projector {proj.driver_name}: {proj.resolution[0]}x{proj.resolution[1]}, "
              f"{proj.bit_depth}-bit, latency {proj.latency_ms:g} ms")
        if tt is not None:
            print(f"  turntable {tt.driver_name}: at {tt.angle_deg:g} deg")
        cal = rig.calibration_path
        if cal is not None:
            from fringescan.processing.session import load_calibration

            c = load_calibration(cal)
            ok = tuple(c.camera.size) == tuple(cam.resolution) and \
                tuple(c.projector.size) == tuple(proj.resolution)
            print(f"  calibration {cal}: camera {c.camera.size[0]}x{c.camera.size[1]}, "
                  f"projector {c.projector.size[0]}x{c.projector.size[1]}"
                  + ("" if ok else "  <- does NOT match the devices"))
            if not ok:
                return _fail("the calibration is for other image sizes than the rig's devices")
        else:
            print("  calibration: none (a virtual scene's truth is used)" if rig.scene is not None
                  else "  calibration: none yet (see `fringescan calibrate capture`)")
    return 0


def cmd_rig_new(args: argparse.Namespace) -> int:
    from fringescan.devices.registry import discover_drivers
    from fringescan.devices.rig import save_rig_file

    out = Path(args.rig)
    if out.exists() and not args.force:
        return _fail(f"{out} exists (use --force to replace it)")
    reg = discover_drivers()
    statuses = {(s.kind, s.name): s for s in reg.status(detect=True)}
    spec: dict = {"format": "fringescan-rig", "version": 1, "name": out.stem}
    choice = {"camera": args.camera, "projector": args.projector, "turntable": args.turntable}
    for kind, name in choice.items():
        if name is None:
            continue
        st = statuses.get((kind, name))
        if st is None:
            return _fail(f"no {kind} driver '{name}' (see `fringescan devices`)")
        section: dict = {"driver": name}
        cls = reg.get(kind, name)
        id_keys = [s.name for s in cls.settings if s.name in ("serial", "screen", "port",
                                                              "device", "device_id")]
        if st.devices and id_keys:
            key = id_keys[0]
            setting = next(s for s in cls.settings if s.name == key)
            value = st.devices[0].id
            section[key] = int(value) if setting.type == "int" else value
        spec[kind] = section
    if args.calibration:
        spec["calibration"] = args.calibration
    if any(spec.get(k, {}).get("driver") == "virtual" for k in ("camera", "projector")):
        spec["scene"] = {"object": "bunny", "seed": 0}
    save_rig_file(out, spec)
    print(f"wrote {out}; edit its settings (`fringescan devices --settings` lists them) and "
          f"check it with `fringescan rig check {out}`")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("devices", help="list the device drivers, their libraries and the "
                                       "devices connected now",
                       description="Every camera, projector and turntable driver (built in or "
                                   "from a plugin), whether its library is installed, and the "
                                   "devices it can see now (serial numbers, screens, ports).")
    d.add_argument("--settings", action="store_true",
                   help="also list each driver's rig-file settings with units and ranges")
    d.add_argument("--no-detect", action="store_true",
                   help="do not look for connected devices (faster)")
    d.add_argument("--json", action="store_true", help="machine-readable output")
    d.set_defaults(func=cmd_devices)

    r = sub.add_parser("rig", help="check or create a rig file",
                       description="Rig files say which drivers and settings a scanner uses "
                                   "(README: Scanning with your own hardware).")
    rs = r.add_subparsers(dest="rig_command", metavar="ACTION", required=True)
    c = rs.add_parser("check", help="validate a rig file and open its devices once")
    c.add_argument("rig", help="rig file (YAML or JSON)")
    c.add_argument("--no-open", action="store_true", help="only validate the file")
    c.set_defaults(func=cmd_rig_check)
    n = rs.add_parser("new", help="write a rig file for the devices detected now")
    n.add_argument("rig", help="rig file to write (.yml or .json)")
    n.add_argument("--camera", default="virtual", help="camera driver (default: virtual)")
    n.add_argument("--projector", default="virtual", help="projector driver (default: virtual)")
    n.add_argument("--turntable", default=None,
                   help="turntable driver (default: none; 'manual' to turn by hand)")
    n.add_argument("--calibration", default=None, help="calibration file (relative to the rig)")
    n.add_argument("--force", action="store_true", help="replace an existing file")
    n.set_defaults(func=cmd_rig_new)
