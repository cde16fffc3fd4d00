"""A real Ray cluster of two nodes on one machine for the tests, reachable on the loopback address only.

Every process of it (the head's GCS, raylets, agents and workers, the sweep's driver) runs inside a
network namespace of its own that holds nothing but `lo`: whatever a Ray process binds (the GCS and
the raylets bind every interface of their namespace), it can only listen on and talk to 127.0.0.1,
so the tests send no traffic to any other address of the machine. The head and the second node
are started by `ray start` from folders of their own, with temporary folders of their own, and
with Ray's token authentication (a token generated for the cluster, given to every process).
Stopping the cluster ends exactly the processes inside that namespace, by id.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CLONE_NEWNET = 0x40000000
PORT = 6380
RAY = str(Path(sys.executable).parent / "ray")

# The namespace's holder: a new network namespace with its loopback interface up, kept while stdin is open
_HOLDER = """
import ctypes, fcntl, socket, struct, sys
if ctypes.CDLL(None, use_errno=True).unshare(0x40000000) != 0:
    print("unshare failed: errno", ctypes.get_errno(), flush=True)
    sys.exit(1)
with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # SIOCGIFFLAGS, SIOCSIFFLAGS: lo up
    flags = struct.unpack("16sH", fcntl.ioctl(s, 0x8913, struct.pack("16sH", b"lo", 0))[:18])[1]
    fcntl.ioctl(s, 0x8914, struct.pack("16sH", b"lo", flags | 1))
print("ready", flush=True)
sys.stdin.read()
"""


class NamespaceUnavailable(RuntimeError):
    pass


class LoopbackCluster:
    """`ray start` head + second node (1 CPU each) in a loopback-only network namespace."""

    def __init__(self, root: Path | None = None):
        # short paths: Ray's socket paths under its temporary folder must stay under 108 bytes
        self.root = Path(tempfile.mkdtemp(prefix="slfm-ray-", dir="/tmp")) if root is None else root
        self.holder: subprocess.Popen | None = None
        self.netns_fd: int | None = None
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token",
                    "RAY_AUTH_TOKEN_PATH": str(self.root / "auth_token")}
        self.env.pop("RAY_ADDRESS", None)
        self.address = f"127.0.0.1:{PORT}"

    # --- the namespace ---------------------------------------------------------------------------------
    def _enter(self) -> None:  # in a child, before exec
        if ctypes.CDLL(None, use_errno=True).setns(self.netns_fd, CLONE_NEWNET) != 0:
            os._exit(120)

    def popen(self, cmd: list[str], cwd: Path, **kw) -> subprocess.Popen:
        """A process inside the cluster's network namespace."""
        return subprocess.Popen(cmd, cwd=cwd, env=self.env, preexec_fn=self._enter, pass_fds=(self.netns_fd,),
                                **kw)

    def run(self, cmd: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
        proc = self.popen(cmd, cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = proc.communicate(timeout=timeout)
        return subprocess.CompletedProcess(cmd, proc.returncode, out, err)

    def processes(self) -> list[int]:
        """Every process inside the namespace (the holder too)."""
        inode = os.stat(f"/proc/{self.holder.pid}/ns/net").st_ino
        found = []
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    if os.stat(f"/proc/{entry}/ns/net").st_ino == inode:
                        found.append(int(entry))
                except OSError:
                    pass
        return found

    # --- the cluster -------------------------------------------------------------------------------------
    def start(self) -> LoopbackCluster:
        self.holder = subprocess.Popen([sys.executable, "-c", _HOLDER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                       text=True)
        line = self.holder.stdout.readline().strip()
        if line != "ready":
            self.holder.kill()
            raise NamespaceUnavailable(f"cannot make a network namespace here ({line or 'no answer'})")
        self.netns_fd = os.open(f"/proc/{self.holder.pid}/ns/net", os.O_RDONLY)
        home = self.root / "home"  # `ray get-auth-token --generate` writes HOME/.ray/auth_token
        token_env = {k: v for k, v in self.env.items() if k != "RAY_AUTH_TOKEN_PATH"}
        subprocess.run([RAY, "get-auth-token", "--generate"], env={**token_env, "HOME": str(home)}, check=True,
                       capture_output=True, timeout=60)
        (self.root / "auth_token").write_bytes((home / ".ray" / "auth_token").read_bytes())
        common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--object-store-memory", str(80 << 20),
                  "--disable-usage-stats", "--include-log-monitor", "false"]
        for name, extra in (("head", ["--head", "--port", str(PORT), "--include-dashboard", "false",
                                      "--dashboard-host", "127.0.0.1"]),
                            ("node", ["--address", self.address])):
            folder = self.root / name
            folder.mkdir()
            done = self.run([RAY, "start", *extra, *common, "--temp-dir", str(self.root / f"{name}-tmp")], folder,
                            timeout=180)
            if done.returncode != 0:
                raise RuntimeError(f"ray start ({name}) failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
        self._wait_for_nodes(2)
        return self

    def _wait_for_nodes(self, n: int, timeout: float = 60.0) -> None:
        script = ("import ray; ray.init(address='" + self.address + "', logging_level='ERROR'); "
                  "print(sum(1 for x in ray.nodes() if x['Alive']))")
        deadline = time.monotonic() + timeout
        while True:
            done = self.run([sys.executable, "-c", script], self.root, timeout=120)
            if done.returncode == 0 and done.stdout.strip().splitlines()[-1:] == [str(n)]:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"the cluster has not {n} live nodes: {done.stdout[-500:]} {done.stderr[-1500:]}")
            time.sleep(1.0)

    def listening(self) -> list[str]:
        """The local addresses of every TCP socket listening inside the namespace."""
        out = []
        for table in ("tcp", "tcp6"):
            try:
                with open(f"/proc/{self.holder.pid}/net/{table}") as fh:
                    rows = fh.read().splitlines()[1:]
            except OSError:
                continue
            out += [row.split()[1] for row in rows if row.split()[3] == "0A"]  # state 0A: LISTEN
        return out

    def stop(self) -> None:
        if self.holder is None:
            return
        for sig, wait in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            pids = [p for p in self.processes() if p != self.holder.pid]
            for pid in pids:
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while [p for p in self.processes() if p != self.holder.pid] and time.monotonic() < deadline:
                time.sleep(0.1)
        self.holder.stdin.close()
        self.holder.wait(timeout=10)
        os.close(self.netns_fd)
        self.holder = None
