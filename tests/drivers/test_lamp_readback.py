"""LampReadback: what the final read-back says to the operator."""

from __future__ import annotations

from drivers.lamp_readback import ALL_OFF, LampReadback

BANK = "lamp bank (tcp 127.0.0.1:502)"


def test_all_off_only_when_every_coil_was_read_and_none_is_on() -> None:
    assert LampReadback(BANK, True).all_off
    assert not LampReadback(BANK, True, (3,)).all_off
    assert not LampReadback.unknown(BANK, "no reply").all_off


def test_summary_of_an_all_off_read_back() -> None:
    assert LampReadback(BANK, True).summary() == ALL_OFF == "all lamps read back off"


def test_summary_names_each_lamp_still_on_and_says_cut_the_power() -> None:
    text = LampReadback(BANK, True, (49, 59), "switch-off of unit 2: link lost").summary()
    assert text.startswith("LAMPS STILL ON: lamps 49, 59 read back on from lamp bank (tcp 127.0.0.1:502)")
    assert "link lost" in text and text.endswith("cut the lamp power")


def test_summary_of_an_unreadable_bank_says_unknown_never_off() -> None:
    text = LampReadback.unknown(BANK, "no valid reply").summary()
    assert text.startswith("lamp state unknown: lamp bank (tcp 127.0.0.1:502) could not be read back (no valid reply)")
    assert "off" not in text.split("(")[0] and "cut the lamp power" in text


def test_log_form_lists_known_lamps_on_and_error() -> None:
    assert LampReadback(BANK, True, (7,), "x").to_log() == {"known": True, "on": [7], "error": "x"}
