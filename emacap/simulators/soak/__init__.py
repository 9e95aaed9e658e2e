"""A soak test of the whole recording chain, with every fault the simulator injects.

:func:`run_soak` serves the software articulograph over TCP faster than real time
(``speed``) with sensor dropouts, a reference coming loose, byte corruption,
dropped frames, scheduled disconnects, clock drift and a clock jump; restarts the
device once inside a trial (its frame counter starts again at 0); records a
protocol from it in a recorder *process* (the library's ``claim_session``,
:class:`~emacap.acquisition.recorder.Recorder` and ``record_trial``, as
``emacap record --auto`` does) with the simulator's own audio and audio
overflows; starts a second recorder on the session during a trial; SIGKILLs the
recorder inside a trial and resumes the session in a new one. Then it reads the
session back and ties every frame the device made to what the session stored
(:class:`SoakReport`: frames, losses by fault, status against faults, sync and
head-correction error against the ground truth, QA recall and precision, the
recorder's memory over time; :attr:`SoakReport.problems` is what broke).

* :mod:`.plan`: the plan and the device (the served simulator on its scaled clock);
* :mod:`.recorder_process`: the recorder process and its paced audio;
* :mod:`.run`: the run, every fault waiting on the recorder's trial log;
* :mod:`.report`: the analysis and the report.

``tests/test_soak.py`` runs the short form, ``benchmarks/soak.py`` the long one.
"""

from .plan import SoakPlan
from .report import SoakReport, TrialCheck
from .run import run_soak

__all__ = ["SoakPlan", "SoakReport", "TrialCheck", "run_soak"]
