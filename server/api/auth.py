"""Roles: the driver lease, the teacher's password and sessions, and login rate limits.

Everyone observes. One client at a time drives (a lease with a random token that expires
after a spell of inactivity, when its WebSocket closes, or when the teacher revokes it).
The teacher logs in with a password that is only ever held hashed (scrypt with a random
salt): from ``FLYINGBALL_TEACHER_PASSWORD`` or from ``teacher.scrypt`` in the data dir.
There is no default password; without one, teacher features are disabled.

Run ``flyingball set-password --data-dir DATA_DIR`` to store a password file.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

PASSWORD_ENV = "FLYINGBALL_TEACHER_PASSWORD"
PASSWORD_FILE = "teacher.scrypt"
#: scrypt cost: 16 MiB of memory, about 50 ms here; slow enough for guessing, fine for login.
_N, _R, _P = 2**14, 8, 1
_MIN_PASSWORD = 8


def hash_password(password: str, salt: bytes | None = None) -> str:
    """``scrypt$N$r$p$salt$hash`` (hex) for ``password``."""
    salt = salt or secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, n=_N, r=_R, p=_P, dklen=32)
    return f"scrypt${_N}${_R}${_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str) -> bool:
    """True when ``password`` matches a :func:`hash_password` string (constant time)."""
    try:
        kind, n, r, p, salt, digest = stored.strip().split("$")
        if kind != "scrypt":
            return False
        got = hashlib.scrypt(
            password.encode(), salt=bytes.fromhex(salt), n=int(n), r=int(r), p=int(p), dklen=32
        )
    except (ValueError, MemoryError):
        return False
    return hmac.compare_digest(got, bytes.fromhex(digest))


def write_password_file(data_dir: Path, password: str) -> Path:
    """Store the teacher password hashed in ``data_dir/teacher.scrypt`` (mode 600)."""
    if len(password) < _MIN_PASSWORD:
        raise ValueError(f"password: must have at least {_MIN_PASSWORD} characters")
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / PASSWORD_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(hash_password(password) + "\n")
    tmp.chmod(0o600)
    tmp.replace(path)
    return path


def load_password_hash(data_dir: Path | None) -> str | None:
    """The teacher's password hash: the environment variable wins over the data dir file."""
    env = os.environ.get(PASSWORD_ENV)
    if env:
        return hash_password(env)
    if data_dir is not None and (data_dir / PASSWORD_FILE).is_file():
        return (data_dir / PASSWORD_FILE).read_text().strip() or None
    return None


class AuthError(Exception):
    """A request that lacks the right role; ``status`` is the HTTP code (401, 403, 409...)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass
class Lease:
    token: str
    owner: str  # who holds it (the client address): a revoke's cool-down applies to it
    last_seen: float  # the token's last use (a command, an auth, a heartbeat)
    ws_bound: int = 0  # open WebSocket connections that authenticated with this token
    #: when its last WebSocket closed (None: one is open, or it never had one): the page
    #: reconnects within ``reconnect_grace`` and drives on (a Wi-Fi hiccup, a slow page)
    detached: float | None = None
    last_command: float = 0.0  # the driver's last command (idle expiry)
    name: str = ""  # how the class sees the driver (the owner if not given)

    def __post_init__(self) -> None:
        self.last_command = self.last_command or self.last_seen
        self.name = self.name or self.owner


@dataclass
class Auth:
    """All role state of one server; every method takes ``now`` (monotonic s) for tests."""

    password_hash: str | None
    lease_timeout: float = 60.0  # s without a command or heartbeat
    idle_timeout: float = 600.0  # s without a command: the lease ends, WebSocket or not
    #: s a lease waits for its page to reconnect once its last WebSocket closed (the page
    #: tries again after 0.5 s, then 1, 2 and 4 s: a closed tab frees the rig in 10 s)
    reconnect_grace: float = 10.0
    revoke_cooldown: float = 60.0  # s before a driver the teacher revoked may drive again
    session_ttl: float = 4 * 3600.0  # s, teacher sessions
    login_window: float = 60.0  # s
    login_max_failures: int = 5  # per client address per window
    lease: Lease | None = None
    sessions: dict[str, float] = field(default_factory=dict)  # token -> expiry
    failures: dict[str, deque[float]] = field(default_factory=dict)
    revoked: dict[str, float] = field(default_factory=dict)  # owner -> may drive again at
    _login_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    # -- teacher ----------------------------------------------------------------------------
    @property
    def teacher_enabled(self) -> bool:
        return self.password_hash is not None

    def login(self, password: str, client: str, now: float | None = None) -> str:
        """A teacher session token; raises :class:`AuthError` 503, 429 or 401."""
        now = time.monotonic() if now is None else now
        if self.password_hash is None:
            raise AuthError(
                503,
                f"teacher features are disabled: set {PASSWORD_ENV} or run "
                f"'flyingball set-password --data-dir DATA_DIR' to store a password",
            )
        with self._login_lock:  # logins run in worker threads, many at once
            recent = self.failures.setdefault(client, deque())
            while recent and recent[0] < now - self.login_window:
                recent.popleft()
            if len(recent) >= self.login_max_failures:
                wait = recent[0] + self.login_window - now
                raise AuthError(429, f"too many failed logins; try again in {wait:.0f} s")
            recent.append(now)  # counted as failed before the slow check: concurrent tries see it
        if not verify_password(password, self.password_hash):
            raise AuthError(401, "wrong password")
        with self._login_lock:
            recent.clear()
        token = "t-" + secrets.token_urlsafe(24)
        self.sessions[token] = now + self.session_ttl
        return token

    def logout(self, token: str) -> None:
        self.sessions.pop(token, None)

    def is_teacher(self, token: str | None, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        expiry = self.sessions.get(token or "")
        if expiry is None:
            return False
        if expiry < now:
            del self.sessions[token]
            return False
        return True

    # -- driver ---------------------------------------------------------------------------
    def expire(self, now: float | None = None) -> Lease | None:
        """Drop the lease if it timed out (no use for ``lease_timeout`` without a WebSocket,
        its page gone for ``reconnect_grace``, or no command for ``idle_timeout``); returns
        the dropped lease (its ``detached`` set when its page went away)."""
        now = time.monotonic() if now is None else now
        lease = self.lease
        if lease is None:
            return None
        quiet = lease.ws_bound == 0 and now - lease.last_seen > self.lease_timeout
        gone = lease.detached is not None and now - lease.detached > self.reconnect_grace
        if quiet or gone or now - lease.last_command > self.idle_timeout:
            self.lease = None
            return lease
        return None

    def acquire(self, owner: str, now: float | None = None, name: str = "") -> str:
        """Take the lease; :class:`AuthError` 409 while someone else holds it."""
        now = time.monotonic() if now is None else now
        self.expire(now)
        if self.lease is not None:
            raise AuthError(409, f"{self.lease.name} is driving; ask them or the teacher")
        self.revoked = {o: t for o, t in self.revoked.items() if t > now}
        if owner in self.revoked:
            wait = self.revoked[owner] - now
            raise AuthError(
                409, f"the teacher ended your lease; you may drive again in {wait:.0f} s"
            )
        self.lease = Lease("d-" + secrets.token_urlsafe(24), owner, now, name=name)
        return self.lease.token

    def release(self, token: str | None, now: float | None = None) -> bool:
        """Release the lease: its own driver, or the teacher (revoke: that driver may not
        take it again for ``revoke_cooldown`` s). False if nothing held."""
        now = time.monotonic() if now is None else now
        if self.lease is None:
            return False
        if self.is_driver(token, now, touch=False):
            self.lease = None
            return True
        if self.is_teacher(token, now):
            self.revoked[self.lease.owner] = now + self.revoke_cooldown
            self.lease = None
            return True
        raise AuthError(403, "only the driver or the teacher can release the lease")

    def bind(self) -> None:
        """A WebSocket authenticated with the lease's token (the page is back)."""
        if self.lease is not None:
            self.lease.ws_bound += 1
            self.lease.detached = None

    def unbind(self, now: float | None = None) -> bool:
        """A WebSocket of the lease's token closed; True when it was the last one (the
        lease then waits ``reconnect_grace`` for the page to come back)."""
        lease = self.lease
        if lease is None:
            return False
        lease.ws_bound -= 1
        if lease.ws_bound > 0:
            return False
        lease.detached = lease.last_seen = time.monotonic() if now is None else now
        return True

    def is_driver(self, token: str | None, now: float | None = None, touch: bool = True) -> bool:
        now = time.monotonic() if now is None else now
        self.expire(now)
        lease = self.lease
        if lease is None or not token or not hmac.compare_digest(lease.token, token):
            return False
        if touch:
            lease.last_seen = now
        return True

    def require_command(self, token: str | None, now: float | None = None) -> str:
        """The role allowed to command ("driver" or "teacher"); 401/403 otherwise."""
        if not token:
            raise AuthError(401, "commands need a token: take the driver lease (POST /api/driver)")
        if self.is_driver(token, now):
            assert self.lease is not None
            self.lease.last_command = time.monotonic() if now is None else now
            return "driver"
        if self.is_teacher(token, now):
            return "teacher"
        raise AuthError(403, "you are observing: only the driver (or the teacher) can command")

    def require_teacher(self, token: str | None, now: float | None = None) -> None:
        if not token:
            raise AuthError(401, "teacher login needed (POST /api/login)")
        if not self.is_teacher(token, now):
            raise AuthError(403, "only the teacher can do this (or the session expired)")

    def driver_info(self) -> dict | None:
        return None if self.lease is None else {"owner": self.lease.name}
