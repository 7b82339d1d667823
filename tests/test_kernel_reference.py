"""The kernel reproduces, bit for bit, the results stored from the kernel of commit 8197ca7:
every trace column, the final state rows and the metrics of each reference case
(tests/kernel_support.py says what each case covers and how to regenerate the file)."""

import json

import pytest
from kernel_support import CASES, REFERENCE, summary

STORED = json.loads(REFERENCE.read_text())


def test_the_reference_file_has_every_case():
    assert list(STORED) == list(CASES)


@pytest.mark.parametrize("name", list(CASES))
def test_the_kernel_reproduces_the_stored_reference_bit_for_bit(name):
    got = summary(CASES[name]())
    want = STORED[name]
    assert list(got) == list(want)
    differ = [f"{k}: stored {want[k]} / now {got[k]}" for k in want if got[k] != want[k]]
    assert not differ, "\n".join(differ)
