"""The safety stop relay: the interlock's stop path in a process of its own, out of the GIL.

In the control process the stop path is Python on three threads (serial reader, interlock,
CAN notifier) that share one GIL with perception: a stop waits whenever the GIL holder is off
the CPU, tens of milliseconds on a loaded 2-core robot (docs/safety.md). The relay takes that
path out: a small single-threaded process that owns the scanner's serial port, parses every
telegram itself and, on a protective-field intrusion, a scanner status error or scanner silence
(``silence_s``), sends the drives' quick-stop RPDOs (controlword 0x02, velocity 0: the frames
``hal.cia402`` sends for ``quick_stop()``) on its own CAN socket. Then it forwards the bytes,
unchanged, into a pty that the control process's ``S300Reader`` reads, so the ``SafetyInterlock``
there sees every telegram as before and holds, slows and releases as before. The relay stops;
it never releases: a quick-stopped CiA-402 drive stays stopped until the interlock re-enables it.

Stops are sent on edges (the first bad telegram after a good one, the start of a silence), so a
robot held stopped is not flooded with frames. If the relay dies, the pty closes, the reader
fails and the interlock stops the drives ("scanner failed"); if the control process dies, the
relay exits (its parent changed).

    relay = StopRelay("/dev/ttyUSB0", interface="socketcan", channel="can0", nodes=(1, 2))
    reader = S300Reader(relay.reader_path)  # instead of the serial port itself

Run alone (field check): ``python -m app.stop_relay --scanner /dev/ttyUSB0 --interface socketcan
--channel can0 --nodes 1,2`` (no forwarding; prints each stop).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import IO, Any

import structlog

from hal.child_process import end_child
from hal.types import HalOpenError

__all__ = ["StopRelay", "relay_main"]

log = structlog.get_logger(__name__)

READY_TIMEOUT_S = 10.0  # python + can + pyserial imports on a Celeron


def _say(event: str, **kw: Any) -> None:
    """One JSON line on stdout: the parent reads "ready", logs the rest."""
    sys.stdout.write(json.dumps({"event": event, **kw}) + "\n")
    sys.stdout.flush()


def _realtime_priority() -> str:
    """SCHED_FIFO where allowed (root, or CAP_SYS_NICE in the unit), else a higher nice."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        return "SCHED_FIFO 20"
    except (OSError, AttributeError):
        pass
    try:
        os.nice(-10)
        return "nice -10"
    except OSError:
        return "normal"


def relay_main(argv: Sequence[str] | None = None) -> int:
    """The relay process (see the module docstring)."""
    import can
    import serial

    from hal.cia402 import RPDO_FRAME
    from hal.cia402_state import CW_QUICK_STOP
    from hal.sick_s300 import S300Parser

    p = argparse.ArgumentParser(prog="python -m app.stop_relay", description=__doc__.splitlines()[0])
    p.add_argument("--scanner", required=True, help="the scanner's serial port (pyserial URL)")
    p.add_argument("--baudrate", type=int, default=500_000)
    p.add_argument("--forward-fd", type=int, default=-1, help="pty master to forward the bytes into")
    p.add_argument("--interface", required=True, help="python-can interface (socketcan on the robot)")
    p.add_argument("--channel", required=True)
    p.add_argument("--nodes", required=True, help="drive node ids, comma separated")
    p.add_argument("--silence-ms", type=float, default=80.0)
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # close the bus and port on the way out
    nodes = [int(n) for n in args.nodes.split(",") if n.strip()]
    parent = os.getppid()
    priority = _realtime_priority()
    try:
        port = serial.serial_for_url(args.scanner, baudrate=args.baudrate, timeout=0)
    except (serial.SerialException, OSError, ValueError) as exc:
        _say("error", error=f"scanner port {args.scanner}: {' '.join(str(exc).split())}")
        return 2
    try:
        # it only sends: the test double is told so (a socket nobody reads would hold its senders)
        extra: dict[str, Any] = {"receive": False} if args.interface == "roomnav_unix" else {}
        bus = can.Bus(interface=args.interface, channel=args.channel, **extra)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        _say("error", error=f"CAN {args.interface}:{args.channel}: {' '.join(str(exc).split())}")
        port.close()
        return 2
    stop_frames = [
        can.Message(arbitration_id=0x200 + n, data=RPDO_FRAME.pack(CW_QUICK_STOP, 0), is_extended_id=False)
        for n in nodes
    ]
    parser = S300Parser()
    silence_s = args.silence_ms / 1e3
    forward = args.forward_fd
    fd = port.fileno()
    armed = True  # a stop goes out on the first bad telegram after a good one
    silent = False
    last_scan = time.monotonic()
    stops = 0

    def stop(reason: str, **detail: Any) -> None:
        nonlocal stops
        sent = time.time()  # on the bus clock (the double stamps frames with time.time() too)
        for frame in stop_frames:
            try:
                bus.send(frame)
            except can.CanError as exc:  # keep going: the other drive, and the next stop, matter
                _say("send_failed", error=str(exc), cob=hex(frame.arbitration_id))
        stops += 1
        _say("stop", reason=reason, stops=stops, t=sent, **detail)

    _say("ready", priority=priority, nodes=nodes, scanner=args.scanner)
    try:
        while True:
            now = time.monotonic()
            wait = max(0.0, min(0.05, last_scan + silence_s - now)) if not silent else 0.05
            ready, _, _ = select.select([fd], [], [], wait)
            now = time.monotonic()
            woke = time.time()
            if os.getppid() != parent:
                return 0  # the control process is gone; its successor starts a new relay
            data = b""
            if ready:
                try:
                    data = port.read(max(1, port.in_waiting))
                except (serial.SerialException, OSError) as exc:
                    stop("scanner port failed", error=" ".join(str(exc).split()))
                    return 1
            if data:
                for scan in parser.feed(data, now):
                    last_scan, silent = now, False
                    if not scan.status_ok or scan.protective_field:
                        if armed:
                            status = f"scanner status 0x{scan.status:04X}"
                            why = "protective field" if scan.status_ok else status
                            stop(why, scan=scan.scan_number, woke=woke)
                        armed = False
                    else:
                        armed = True
                if forward >= 0:
                    try:
                        os.write(forward, data)
                    except BlockingIOError:
                        pass  # the control process is not reading: its interlock goes silent and stops
                    except OSError:
                        forward = -1  # nobody holds the other end any more
            elif not silent and now - last_scan > silence_s:
                silent = True
                armed = True
                stop("scanner silent", silent_ms=round((now - last_scan) * 1e3, 1))
    except KeyboardInterrupt:
        return 0
    finally:
        bus.shutdown()
        port.close()


class StopRelay:
    """Start the relay process between the scanner port and the control process's reader.

    ``reader_path`` is the pty to open the ``S300Reader`` on. ``close()`` ends the relay. Its
    stop lines (JSON) are logged from a reader thread of this process, off the stop path.
    """

    def __init__(
        self,
        scanner: str,
        *,
        interface: str,
        channel: str,
        nodes: Sequence[int],
        silence_s: float = 0.08,
        baudrate: int = 500_000,
    ) -> None:
        from hal.sim.s300_emulator import open_pty  # a raw pty pair; nothing simulated about it

        master, self.reader_path = open_pty()
        cmd = [
            sys.executable, "-m", "app.stop_relay", "--scanner", scanner, "--baudrate", str(baudrate),
            "--forward-fd", str(master), "--interface", interface, "--channel", channel,
            "--nodes", ",".join(str(n) for n in nodes), "--silence-ms", str(silence_s * 1e3),
        ]
        try:
            self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, pass_fds=(master,))
        finally:
            os.close(master)  # the relay holds it now: when it dies, the reader sees the pty close
        assert self._proc.stdout is not None
        self._out: IO[str] = self._proc.stdout
        self.stops = 0
        self.recent: deque[dict[str, Any]] = deque(maxlen=256)  # the last stops it reported
        first = self._first_line()
        if first.get("event") != "ready":
            self.close()
            raise HalOpenError(f"safety stop relay did not start: {first.get('error') or first}")
        self.priority = str(first.get("priority", ""))
        import threading

        self._thread = threading.Thread(target=self._log_lines, name="stop-relay-log", daemon=True)
        self._thread.start()

    def _first_line(self) -> dict[str, Any]:
        ready, _, _ = select.select([self._out], [], [], READY_TIMEOUT_S)
        line = self._out.readline() if ready else ""
        if not line:
            return {"error": f"no answer in {READY_TIMEOUT_S:.0f} s (exit code {self._proc.poll()})"}
        try:
            out: dict[str, Any] = json.loads(line)
        except json.JSONDecodeError:
            return {"error": line.strip()}
        return out

    def _log_lines(self) -> None:
        for line in self._out:
            try:
                msg = json.loads(line)
            except json.JSONDecodeError:
                log.warning("stop_relay_output", line=line.strip())
                continue
            if msg.get("event") == "stop":
                self.stops += 1
                self.recent.append(msg)
                log.error("stop_relay_stop", **{k: v for k, v in msg.items() if k != "event"})
            else:
                log.warning("stop_relay", **msg)

    def alive(self) -> bool:
        return self._proc.poll() is None

    def close(self) -> None:
        end_child(self._proc)
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout=2.0)  # it ends at the pipe's end of file
        if self._proc.stdout is not None:
            self._proc.stdout.close()

    def __enter__(self) -> StopRelay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    raise SystemExit(relay_main())
