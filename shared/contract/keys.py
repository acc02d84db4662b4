"""Every Zenoh key expression of riskchat, namespaced by robot id. No other module spells a key."""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "rc"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,48}$")

SERVICES: tuple[str, ...] = ("perception", "dialog", "simulator", "decision", "robot_bridge")
# Who publishes tokens, as the key says: the hub's access control (shared/data/access.toml) lets
# only the robot's own user put on tokens/robot (perception: the diver's markers) and operators on
# tokens/operator, so a token's role is bound to the credentials of its publisher.
TOKEN_ROLES: tuple[str, ...] = ("robot", "operator")


def check_id(value: str, what: str = "id") -> str:
    """Refuse ids that would change a key's meaning (wildcards, slashes, '@', empty)."""
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must be 1-48 letters, digits, '_' or '-'")
    return value


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot."""

    robot: str

    def __post_init__(self) -> None:
        check_id(self.robot, "robot id")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.robot}"

    @property
    def all(self) -> str:
        """Every data key of this robot (liveliness lives apart, under @live)."""
        return f"{self.prefix}/**"

    def tokens_of(self, role: str) -> str:
        """The key the token sources of one role publish on (the hub checks who may put there)."""
        if role not in TOKEN_ROLES:
            raise ValueError(f"token role {role!r} must be one of {', '.join(TOKEN_ROLES)}")
        return f"{self.prefix}/tokens/{role}"

    @property
    def tokens_all(self) -> str:
        """The tokens of every role (the dialog's, the bridge's and the displays' subscription)."""
        return f"{self.prefix}/tokens/*"

    def token_source(self, key: str, named: str) -> str:
        """The source of a token published on `key` that names source `named`: the key's role (its
        publisher's credentials') and that id, as token_identity names it. ValueError when the key
        is not a token key of this robot or the id could change a key's meaning."""
        parts = key.split("/")
        if len(parts) != 4 or "/".join(parts[:3]) != f"{self.prefix}/tokens" or parts[3] not in TOKEN_ROLES:
            raise ValueError(f"not a token key of robot {self.robot} (rc/{self.robot}/tokens/{'|'.join(TOKEN_ROLES)}): {key}")
        return self.token_identity(parts[3], check_id(named, "token source"))

    @staticmethod
    def led_token_ref(identity: str, seq: int) -> str:
        """The ref of the robot's LedAck for one token: the console matches it to the token it heard."""
        return f"{identity[:40]}.{seq}"

    @staticmethod
    def token_identity(role: str, source: str) -> str:
        """A token source as the dialog names it downstream (utterances, questions, answers): its
        role and its id, so an operator's source named like one of the robot's is another source."""
        return f"{role}:{source}"

    @property
    def perception_play(self) -> str:
        return f"{self.prefix}/perception/play"

    @property
    def perception_gesture(self) -> str:
        return f"{self.prefix}/perception/gesture"

    @property
    def perception_frames(self) -> str:
        return f"{self.prefix}/perception/frames"

    @property
    def candidates(self) -> str:
        return f"{self.prefix}/dialog/candidates"

    @property
    def dialog_ahead(self) -> str:
        """LookAhead: the programs an utterance in progress would decode to, priced ahead by the decision."""
        return f"{self.prefix}/dialog/ahead"

    @property
    def decision(self) -> str:
        return f"{self.prefix}/decision"

    @property
    def dialog_utterance(self) -> str:
        """A source started an utterance or discarded it (DELETE): its open questions are superseded."""
        return f"{self.prefix}/dialog/utterance"

    @property
    def confirm_state(self) -> str:
        """Every transition of every question (an advanced publisher with history: state, not events)."""
        return f"{self.prefix}/confirm/state"

    @property
    def confirm_questions(self) -> str:
        """Queryable of the decision service: the current state of its questions."""
        return f"{self.prefix}/confirm/questions"

    @property
    def confirm_answer(self) -> str:
        """Queryable of the decision service: an answer names its question and gets a receipt."""
        return f"{self.prefix}/confirm/answer"

    @property
    def bridge_command(self) -> str:
        return f"{self.prefix}/bridge/command"

    @property
    def bridge_ack(self) -> str:
        return f"{self.prefix}/bridge/ack"

    @property
    def led(self) -> str:
        return f"{self.prefix}/bridge/led"

    @property
    def telemetry(self) -> str:
        return f"{self.prefix}/bridge/telemetry"

    @property
    def heartbeat(self) -> str:
        return f"{self.prefix}/tether/heartbeat"

    @property
    def errors(self) -> str:
        return f"{self.prefix}/errors"

    def sim_worker(self, worker_id: str) -> str:
        return f"{self.prefix}/sim/worker/{check_id(worker_id, 'worker id')}"

    @property
    def sim_workers(self) -> str:
        return f"{self.prefix}/sim/worker/*"

    def live(self, service: str, instance: str) -> str:
        if service not in SERVICES and service not in ("cli", "tether"):
            raise ValueError(f"unknown service {service!r}")
        return f"{self.prefix}/@live/{service}/{check_id(instance, 'instance id')}"

    def service_info(self, service: str, instance: str) -> str:
        """Queryable of each service instance: its ServiceInfo (host, pid, start, version)."""
        if service not in SERVICES:
            raise ValueError(f"unknown service {service!r}")
        return f"{self.prefix}/service/{service}/{check_id(instance, 'instance id')}"

    def live_service(self, service: str) -> str:
        return f"{self.prefix}/@live/{service}/*"

    @property
    def live_all(self) -> str:
        return f"{self.prefix}/@live/*/*"

    @staticmethod
    def parse_live(key: str) -> tuple[str, str]:
        """(service, instance) of a liveliness key."""
        parts = key.split("/")
        if len(parts) != 5 or parts[0] != ROOT or parts[2] != "@live":
            raise ValueError(f"not a liveliness key: {key}")
        return parts[3], parts[4]
