"""One mapping between the three vocabularies a trial's end is told in: the loop's, the
registry's and a protocol run's."""

import pytest

from hilctl.api.supervisor import _recorded
from hilctl.protocols.runner import StepOutcome
from hilctl.registry import STATUSES, RecordStatus
from hilctl.runtime.status import TrialStatus, outcome_of_record, record_of_outcome


@pytest.mark.parametrize(("loop", "recorded", "outcome"), [
    (TrialStatus.DONE, RecordStatus.DONE, StepOutcome.COMPLETED),
    (TrialStatus.COLLAPSED, RecordStatus.DONE, StepOutcome.COLLAPSED),  # a valid trial
    (TrialStatus.ABORTED, RecordStatus.ABORTED, StepOutcome.FAULT),
    (TrialStatus.FAILED, RecordStatus.FAILED, StepOutcome.FAULT),
    (TrialStatus.INTERRUPTED, RecordStatus.FAILED, StepOutcome.FAULT),
])
def test_every_way_a_trial_ends_has_one_record_and_one_outcome(loop, recorded, outcome):
    assert loop.recorded == recorded and loop.outcome == outcome
    assert _recorded(loop.value) == recorded
    collapsed = loop == TrialStatus.COLLAPSED
    assert outcome_of_record(loop.recorded, collapsed) == outcome or loop == TrialStatus.ABORTED
    assert record_of_outcome(outcome) == (RecordStatus.FAILED if outcome == StepOutcome.FAULT
                                          else RecordStatus.DONE)


def test_an_unknown_end_is_a_failure_and_the_registry_knows_every_status():
    assert _recorded("exploded") == RecordStatus.FAILED and _recorded(None) == RecordStatus.FAILED
    assert set(STATUSES) == {s.value for s in RecordStatus}
    assert {s.recorded for s in TrialStatus} <= set(RecordStatus)
