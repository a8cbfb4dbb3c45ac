"""What the relay board reported for every lamp after the final switch-off: the only ground for saying "off"."""

from __future__ import annotations

from dataclasses import dataclass

ALL_OFF = "all lamps read back off"
CUT_POWER = "cut the lamp power"


@dataclass(frozen=True)
class LampReadback:
    """The final read-back of a lamp bank: `known` when every coil was read, `lamps_on` those that read on,
    `error` what failed on the way (a switch-off write that failed, or why the coils could not be read)."""

    device: str
    known: bool
    lamps_on: tuple[int, ...] = ()
    error: str = ""

    @classmethod
    def unknown(cls, device: str, why: str) -> LampReadback:
        """A bank that could not be read at all (connection dropped, no reply, never reached)."""
        return cls(device, known=False, error=why)

    @property
    def all_off(self) -> bool:
        """True only when every coil was read back and none was on."""
        return self.known and not self.lamps_on

    def summary(self) -> str:
        """One line for the operator: all off, the lamps still on and what to do, or that the state is unknown."""
        if self.all_off:
            return ALL_OFF
        if self.known:
            lamps = ", ".join(map(str, self.lamps_on))
            why = f" ({self.error})" if self.error else ""
            return (f"LAMPS STILL ON: lamp{'s' if len(self.lamps_on) > 1 else ''} {lamps} read back on from "
                    f"{self.device} after the switch-off{why}; {CUT_POWER}")
        return (f"lamp state unknown: {self.device} could not be read back ({self.error}); a lamp may still be lit: "
                f"check the lamps and {CUT_POWER} if any is on")

    def to_log(self) -> dict[str, object]:
        """The log.jsonl form: known, on (lamp numbers), error."""
        return {"known": self.known, "on": list(self.lamps_on), "error": self.error}
