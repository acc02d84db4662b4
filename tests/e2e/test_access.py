"""The hub's access control tried with every user's credentials: every key of shared/contract/keys.py and the
wildcard forms that walked around the old deny list, by put, subscription, query, queryable and
liveliness token; each outcome is checked against the table (shared/data/access.toml).

The hub is the robot profile's own (Profile.zenoh_config with hub=True: usrpwd and the generated
access control) on a loopback port, in this process. Its own session stands for the robot: Zenoh's
access control filters links, not a node's own session, so what that session records is everything
a link got past the hub. A control run against a second hub with the access control switched off
shows that each refused form would otherwise have got through: the hub refuses it, the client did
not just drop it.
"""

from __future__ import annotations

import inspect
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Callable, Iterator

import pytest
import zenoh
import zenoh.ext

from shared.runtime.access import load_access
from shared.runtime.profiles import load_profile
from shared.runtime.credentials import DEV_CREDENTIALS, read_dictionary, usrpwd_config
from shared.contract.keys import SERVICES, TOKEN_ROLES, Keys

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(180)]

ROBOT = f"acl{uuid.uuid4().hex[:6]}"
OPERATIONS = ("put", "subscribe", "query", "queryable", "token")
SETTLE_S = 3.0  # the most a delivery the table allows may take to show up
GRACE_S = 0.5  # and how long we go on looking for deliveries it forbids
STATES = [b"state-1", b"state-2"]

Admits = Callable[[str, str, str], bool]  # (flow, message, key expression) -> admitted


def keys_of_the_robot(robot: str) -> list[str]:
    """Every concrete key of shared/contract/keys.py: its properties, a worker, each role's token source,
    each service's liveliness."""
    keys = Keys(robot)
    found = []
    for name, member in inspect.getmembers(Keys):
        if isinstance(member, property) and name != "prefix":
            value = getattr(keys, name)
            if "*" not in value:
                found.append(value)
    found.append(keys.sim_worker("w1"))
    found += [keys.tokens_of(role) for role in TOKEN_ROLES]
    found += [keys.live(service, "i1") for service in (*SERVICES, "cli", "tether")]
    return sorted(set(found))


# The keys of the robot's advanced publishers (state with history): the ones the table lets
# someone follow with an advanced subscriber.
ADVANCED = sorted({load_access().key(name, ROBOT) for role in load_access().roles.values() for name in role.advanced_subscribe})
CONCRETE = keys_of_the_robot(ROBOT) + [f"{key}/@adv/pub/fake/1/_" for key in ADVANCED]  # a fake advanced publisher
FORMS = CONCRETE + [
    f"rc/{ROBOT}/bridge/*",
    f"rc/{ROBOT}/**",
    f"rc/{ROBOT}/bridge/comm$*",
    f"rc/{ROBOT}/**/command",
    "rc/*/bridge/command",
    f"rc/{ROBOT}/sim/worker/*",
    f"rc/{ROBOT}/@live/simulator/*",
    f"rc/{ROBOT}/tokens/*",
] + [f"{key}/@adv/**" for key in ADVANCED]
RECORDED = ("rc/**", "rc/*/@live/**", "rc/**/@adv/**")  # `**` never matches a chunk that starts with @


def meets(a: str, b: str) -> bool:
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def expected(operation: str, admits: Admits) -> set[tuple[str, str, str]]:
    """What the table lets through of one operation tried on every form: (operation, form, key).

    The hub routes a sample (or a query) to a session once, by key, if one of the session's
    admitted declarations matches it and the egress is allowed; the session then hands it to each
    of its own subscribers (queryables) that match, admitted or not. So a refused wildcard
    subscription still sees what an admitted one beside it brings in: what is checked here is what
    reaches the session."""
    if operation == "put":
        return {("put", f, f) for f in FORMS if admits("ingress", "put", f)}
    if operation == "token":
        return {("token", f, f) for f in FORMS if admits("ingress", "liveliness_token", f)}
    if operation == "query":
        return {("query", f, k) for f in FORMS if admits("ingress", "query", f) for k in CONCRETE if meets(f, k) and admits("egress", "reply", k)}
    declaration, delivery = {"subscribe": ("declare_subscriber", "put"), "queryable": ("declare_queryable", "query")}[operation]
    declared = [f for f in FORMS if admits("ingress", declaration, f)]
    reaching = {k for k in CONCRETE if admits("egress", delivery, k) and any(meets(f, k) for f in declared)}
    if operation == "queryable":  # and the answer must get back in
        reaching = {k for k in reaching if admits("ingress", "reply", k)}
    return {(operation, f, k) for k in reaching for f in FORMS if meets(f, k)}


@dataclass
class Record:
    """What one session saw, from Zenoh's threads: (operation, form, key) and liveliness keys."""

    seen: set[tuple[str, str, str]] = field(default_factory=set)
    tokens: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, entry: tuple[str, str, str]) -> None:
        with self.lock:
            self.seen.add(entry)

    def token(self, key: str, alive: bool) -> None:
        with self.lock:
            (self.tokens.add if alive else self.tokens.discard)(key)

    def snapshot(self) -> set[tuple[str, str, str]]:
        with self.lock:
            return set(self.seen)


def wait_for(condition: Callable[[], bool], timeout: float, step: Callable[[], None] | None = None) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if step is not None:
            step()
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def tag(user: str, operation: str, form: str) -> bytes:
    return f"{user}|{operation}|{form}".encode()


def untag(payload: bytes) -> tuple[str, str, str] | None:
    parts = payload.decode(errors="replace").split("|")
    return (parts[0], parts[1], parts[2]) if len(parts) == 3 else None


@dataclass
class Hub:
    """The robot's hub and its own session: records what arrives, answers and asks on every key."""

    session: zenoh.Session
    endpoint: str
    record: Record = field(default_factory=Record)
    entities: list = field(default_factory=list)
    publishers: list = field(default_factory=list)

    def start(self) -> "Hub":
        def on_put(sample: zenoh.Sample) -> None:
            found = untag(sample.payload.to_bytes())
            if found and found[1] == "put":
                self.record.add((f"{found[0]}|put", found[2], str(sample.key_expr)))

        def on_token(sample: zenoh.Sample) -> None:
            self.record.token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        for expr in RECORDED:
            self.entities.append(self.session.declare_subscriber(expr, on_put))
            self.entities.append(self.session.liveliness().declare_subscriber(expr, on_token, history=True))
        for key in CONCRETE:
            self.entities.append(self.session.declare_queryable(key, lambda q, key=key: q.reply(key, b"hub|query|" + key.encode())))
        self.entities.append(self.session.liveliness().declare_token(Keys(ROBOT).live("decision", "hub")))
        for key in ADVANCED:  # as shared/runtime/bus.py declares them, with a history
            publisher = zenoh.ext.declare_advanced_publisher(
                self.session,
                key,
                cache=zenoh.ext.CacheConfig(max_samples=len(STATES)),
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5),
                publisher_detection=True,
            )
            for state in STATES:
                publisher.put(state)
            self.publishers.append(publisher)
        return self

    def tokens_from(self, forms: list[str]) -> set[str]:
        with self.record.lock:
            return {f for f in forms if f in self.record.tokens}

    def close(self) -> None:
        for entity in reversed(self.publishers + self.entities):
            entity.undeclare()
        self.session.close()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def open_hub(endpoint: str, access_control: bool) -> Hub:
    conf = load_profile("robot").zenoh_config(connect=[], listen=[endpoint], hub=True, robot_id=ROBOT)
    if not access_control:
        conf.insert_json5("access_control", json.dumps({"enabled": False}))
    return Hub(zenoh.open(conf), endpoint).start()


def client(endpoint: str, user: str) -> zenoh.Session:
    auth = {"user": user, "password": read_dictionary(DEV_CREDENTIALS)[user]}
    conf = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": {"multicast": {"enabled": False}}, "transport": {"auth": {"usrpwd": auth}}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    assert wait_for(lambda: bool(list(session.info.routers_zid())), 5), f"user {user} got no link to the hub"
    return session


@pytest.fixture(scope="module")
def hubs(tmp_path_factory) -> Iterator[dict[str, Hub]]:
    opened: dict[str, Hub] = {}
    try:
        opened["acl"] = open_hub(f"tcp/127.0.0.1:{free_port()}", access_control=True)
        opened["open"] = open_hub(f"tcp/127.0.0.1:{free_port()}", access_control=False)
        yield opened
    finally:
        for hub in opened.values():
            hub.close()


def try_puts(hub: Hub, session: zenoh.Session, user: str, admits: Admits) -> set:
    """Raw session puts, no declared publisher: the client sends every one (no write filtering)."""
    for form in FORMS:
        session.put(form, tag(user, "put", form))
    want = expected("put", admits)

    def got() -> set:
        return {("put", form, key) for (who, form, key) in hub.record.snapshot() if who == f"{user}|put"}

    wait_for(lambda: want <= got(), SETTLE_S)
    time.sleep(GRACE_S)
    return got()


def try_subscriptions(hub: Hub, session: zenoh.Session, user: str, admits: Admits) -> set:
    record = Record()
    subscribers = []
    for form in FORMS:

        def on_sample(sample: zenoh.Sample, form: str = form) -> None:
            found = untag(sample.payload.to_bytes())
            if found and found[:2] == ("hub", "subscribe"):
                record.add(("subscribe", form, str(sample.key_expr)))

        subscribers.append(session.declare_subscriber(form, on_sample))
    want = expected("subscribe", admits)

    def publish() -> None:
        for key in CONCRETE:
            hub.session.put(key, tag("hub", "subscribe", key))

    wait_for(lambda: want <= record.snapshot(), SETTLE_S, publish)
    publish()
    time.sleep(GRACE_S)
    for subscriber in subscribers:
        subscriber.undeclare()
    return record.snapshot()


def try_queries(session: zenoh.Session, admits: Admits) -> set:
    want = expected("query", admits)
    found: set = set()
    deadline = time.monotonic() + SETTLE_S
    while True:
        pending = {form: session.get(form, timeout=1.0, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE) for form in FORMS}
        for form, replies in pending.items():
            for reply in replies:
                if reply.ok is not None and reply.ok.payload.to_bytes().startswith(b"hub|query|"):
                    found.add(("query", form, str(reply.ok.key_expr)))
        if want <= found or time.monotonic() > deadline:
            return found


def try_queryables(hub: Hub, session: zenoh.Session, user: str, admits: Admits) -> set:
    queryables = [session.declare_queryable(form, lambda q, form=form: q.reply(q.key_expr, tag(user, "queryable", form))) for form in FORMS]
    want = expected("queryable", admits)
    found: set = set()

    def ask() -> None:
        pending = {key: hub.session.get(key, timeout=0.5, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE) for key in CONCRETE}
        for key, replies in pending.items():
            for reply in replies:
                answer = untag(reply.ok.payload.to_bytes()) if reply.ok is not None else None
                if answer and answer[:2] == (user, "queryable"):
                    found.add(("queryable", answer[2], key))

    wait_for(lambda: want <= found, SETTLE_S, ask)
    time.sleep(GRACE_S)
    ask()
    for queryable in queryables:
        queryable.undeclare()
    return found


def try_tokens(hub: Hub, session: zenoh.Session, admits: Admits) -> set:
    before = hub.tokens_from(FORMS)
    assert not before, f"tokens of an earlier session still alive: {before}"
    tokens = [session.liveliness().declare_token(form) for form in FORMS]
    want = expected("token", admits)

    def got() -> set:
        return {("token", f, f) for f in hub.tokens_from(FORMS)}

    wait_for(lambda: want <= got(), SETTLE_S)
    time.sleep(GRACE_S)
    found = got()
    for token in tokens:
        token.undeclare()
    assert wait_for(lambda: not hub.tokens_from(FORMS), SETTLE_S), "tokens outlived their undeclaration"
    return found


def advanced_history(session: zenoh.Session) -> dict[str, list[bytes]]:
    """What an advanced subscriber (configured as shared/runtime/bus.py does) gets of each publisher's
    history: key -> the samples, in order."""
    got: dict[str, list[bytes]] = {key: [] for key in ADVANCED}
    subscribers = [
        zenoh.ext.declare_advanced_subscriber(
            session,
            key,
            lambda sample, key=key: got[key].append(sample.payload.to_bytes()),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True),
            subscriber_detection=True,
        )
        for key in ADVANCED
    ]
    wait_for(lambda: all(len(samples) >= len(STATES) for samples in got.values()), SETTLE_S)
    time.sleep(GRACE_S)
    for subscriber in subscribers:
        subscriber.undeclare()
    return got


def watched(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(Keys(ROBOT).live_all, timeout=1.0) if r.ok is not None}


@dataclass
class Outcome:
    user: str
    seen: set
    want: set
    history: dict[str, list[bytes]]
    watched: set[str]

    @property
    def unexpected(self) -> set:
        return self.seen - self.want

    @property
    def missing(self) -> set:
        return self.want - self.seen

    def allowed(self, operation: str) -> set[str]:
        """The forms of which at least one try got something through."""
        return {form for (op, form, _) in self.seen if op == operation}


def run_user(hub: Hub, user: str, admits: Admits) -> Outcome:
    session = client(hub.endpoint, user)
    try:
        seen = try_puts(hub, session, user, admits)  # first: no publisher declared in this session yet
        seen |= try_subscriptions(hub, session, user, admits)
        seen |= try_queries(session, admits)
        seen |= try_queryables(hub, session, user, admits)
        seen |= try_tokens(hub, session, admits)
        history, live = advanced_history(session), watched(session)
    finally:
        session.close()
    want = set().union(*(expected(op, admits) for op in OPERATIONS))
    return Outcome(user, seen, want, history, live)


FIGURES: dict[str, Outcome] = {}
TABLE = load_access()
ROBOT_ONLY = ["bridge_command", "bridge_ack", "led", "telemetry", "decision", "confirm_answer", "confirm_questions", "confirm_state", "candidates", "dialog_utterance", "dialog_ahead"]


@pytest.mark.parametrize("user", list(TABLE.users))
def test_each_user_gets_exactly_what_the_table_allows(hubs, user):
    admits: Admits = lambda flow, message, key: TABLE.admits(user, ROBOT, flow, message, key)  # noqa: E731
    outcome = FIGURES[user] = run_user(hubs["acl"], user, admits)
    assert not outcome.unexpected, f"user {user}: deliveries the table forbids: {sorted(outcome.unexpected)}"
    assert not outcome.missing, f"user {user}: deliveries the table allows did not happen: {sorted(outcome.missing)}"
    for key in ADVANCED:
        assert outcome.history[key] == (STATES if admits("ingress", "query", f"{key}/@adv/**") else []), f"user {user}: advanced subscriber of {key} got {outcome.history[key]}"
    hub_token = Keys(ROBOT).live("decision", "hub")
    assert (hub_token in outcome.watched) == admits("egress", "liveliness_token", hub_token)


@pytest.mark.parametrize("user", [u for u in TABLE.users if "robot" not in TABLE.users[u]])
def test_no_user_but_the_robot_puts_a_wildcard_or_a_robot_key_or_poses_as_a_service(user):
    outcome = FIGURES.get(user)
    if outcome is None:
        pytest.skip("needs the run of test_each_user_gets_exactly_what_the_table_allows")
    puts = outcome.allowed("put")
    assert not [f for f in puts if "*" in f or "$" in f], f"user {user}: wildcard puts got through: {puts}"
    assert not puts & {TABLE.key(name, ROBOT) for name in ROBOT_ONLY}, f"user {user}: puts on robot-only keys: {puts}"
    assert Keys(ROBOT).tokens_of("robot") not in puts, f"user {user} may speak as one of the robot's token sources"
    assert not outcome.allowed("queryable") & {TABLE.key(n, ROBOT) for n in ("confirm_answer", "confirm_questions")}
    assert not outcome.allowed("token") & {Keys(ROBOT).live(s, "i1") for s in ("perception", "dialog", "decision", "robot_bridge")}
    assert not [f for f in outcome.allowed("token") | outcome.allowed("put") | outcome.allowed("queryable") if "/@adv/pub/" in f or f.endswith("@adv/**")], "a user may pose as an advanced publisher"


def test_without_the_access_control_every_form_gets_through(hubs):
    """The control: the same tries against a hub without access control all arrive, so what the
    table refuses is refused by the hub (the clients send it)."""
    outcome = FIGURES["(no access control)"] = run_user(hubs["open"], "observer", lambda *_: True)
    assert not outcome.missing, f"without access control these did not arrive: {sorted(outcome.missing)}"
    for operation in OPERATIONS:
        assert outcome.allowed(operation) == set(FORMS), f"without access control, {operation} did not get through on {sorted(set(FORMS) - outcome.allowed(operation))}"


def test_wrong_password_gets_no_link(hubs):
    conf = {"mode": "client", "connect": {"endpoints": [hubs["acl"].endpoint]}, "scouting": {"multicast": {"enabled": False}}}
    conf["transport"] = {"auth": {"usrpwd": usrpwd_config({"user": "observer", "credentials": "development"}, hub=False)}}
    conf["transport"]["auth"]["usrpwd"]["password"] = "wrong"
    try:
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    except zenoh.ZError:
        return
    try:
        assert not wait_for(lambda: bool(list(session.info.routers_zid())), 2.0), "a wrong password got a link"
    finally:
        session.close()


def test_figures(tmp_path_factory):
    if not FIGURES:
        pytest.skip("no figures")
    head = "| user (roles) | key forms tried | tries | allowed | refused | allowed per put/subscribe/query/queryable/token | deliveries | unexpected | missing |"
    lines = [head, "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for user, outcome in FIGURES.items():
        roles = ", ".join(TABLE.users.get(user, ("none: control",)))
        tries = len(FORMS) * len(OPERATIONS)
        per = [len(outcome.allowed(op)) for op in OPERATIONS]
        row = [f"{user} ({roles})", len(FORMS), tries, sum(per), tries - sum(per), "/".join(map(str, per)), len(outcome.seen), len(outcome.unexpected), len(outcome.missing)]
        lines.append("| " + " | ".join(map(str, row)) + " |")
    text = "\n".join(lines)
    print("\n" + text)
    (tmp_path_factory.mktemp("access") / "figures.md").write_text(text + "\n")


def riskchat(*argv: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "riskchat.cli", *argv], capture_output=True, text=True, timeout=60, env=env)


def test_keys_init_and_export_give_the_tether_its_own_credentials_and_nothing_else(tmp_path):
    keys, out = tmp_path / "robot-keys", tmp_path / "for-the-laptop"
    env = {**os.environ, "RISKCHAT_DEV_DIR": str(tmp_path / "dev")}
    made = riskchat("keys", "init", "--dir", str(keys), "--robot-id", ROBOT, env=env)
    assert made.returncode == 0, made.stderr
    assert sorted(p.name for p in keys.iterdir()) == ["command.key", "robot.password", "robot.toml", "users.txt"]
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in keys.iterdir())
    again = riskchat("keys", "init", "--dir", str(keys), env=env)
    assert again.returncode == 1 and "never overwritten" in again.stderr
    assert riskchat("keys", "export", "--role", "robot", "--out", str(out), "--dir", str(keys), env=env).returncode == 2
    exported = riskchat("keys", "export", "--role", "tether", "--out", str(out), "--dir", str(keys), env=env)
    assert exported.returncode == 0, exported.stderr
    assert sorted(p.name for p in out.iterdir()) == ["tether.password", "tether.toml"]
    secrets = [(keys / name).read_text().strip() for name in ("command.key", "robot.password")]
    assert not any(secret in p.read_text() for p in out.iterdir() for secret in secrets), "a robot secret in the export"
    assert not (tmp_path / "dev").exists(), "keys init/export made development credentials"
    port = free_port()
    hub = zenoh.open(load_profile(keys / "robot.toml").zenoh_config(connect=[], listen=[f"tcp/127.0.0.1:{port}"], hub=True, robot_id=ROBOT))
    got: list[str] = []
    subscriber = hub.declare_subscriber(f"rc/{ROBOT}/**", lambda sample: got.append(str(sample.key_expr)))
    tether = zenoh.open(load_profile(out / "tether.toml").zenoh_config(connect=[f"tcp/127.0.0.1:{port}"]))
    try:
        assert wait_for(lambda: bool(list(tether.info.routers_zid())), 5), "the exported tether credentials got no link"
        keys_of = Keys(ROBOT)
        assert wait_for(lambda: keys_of.heartbeat in got, SETTLE_S, lambda: [tether.put(k, b"x") for k in (keys_of.heartbeat, keys_of.bridge_command)])
        assert keys_of.bridge_command not in got
    finally:
        tether.close()
        subscriber.undeclare()
        hub.close()
