"""Safety messages every actuator listens to: the e-stop and the commanding client's heartbeat."""

from __future__ import annotations

from services.common.messages import Message, Name, ShortText


class Heartbeat(Message, kw_only=True):
    """`<prefix>/safety/heartbeat`: the commanding client `client` is alive and in charge.

    Every actuator (motors, stage, suction) runs a deadman on it: a moving actuator stops by itself when
    its commanding client has been silent for its configured `deadman_s` (default 0.1 s), independent of
    the Zenoh liveliness lease. Clients beat at a fixed period well under that (the task runner: 20 ms).
    """

    client: Name


class EStop(Message, kw_only=True):
    """`<prefix>/safety/estop`. ANY sample on the key stops every actuator, even one that does not decode."""

    source: Name
    reason: ShortText = ""
