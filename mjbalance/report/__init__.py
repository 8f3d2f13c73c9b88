"""``mjbalance report``: the whole validation in one folder, ``report/README.md`` with its images, videos and JSON.

The report is a set of sections (``sections``, ``videos``), each calling the public function of the module that
computes it. ``quick=True`` (for the test suite) runs fewer models, directions and sizes, short horizons and small
videos; the README says which. Every file the README links to is written before the README itself, and the README
links only to files that exist.

Independent sections run at once in ``workers`` processes (``runner``; the videos wait for Table 1, whose max impulses
they show), and each section's simulations use every CPU (``nthread=0``). Each section has its own progress bar on
stderr, counting its work units (Table 1 rows, models, figures, comparison rows); its time left is the rate of the
units done so far, not a guess. ``build.make_report`` writes the folder (``markdown``: the README's text).
"""

from mjbalance.report.build import make_report, versions
from mjbalance.report.config import ReportConfig, Section
from mjbalance.report.sections import SECTIONS

__all__ = ["SECTIONS", "ReportConfig", "Section", "make_report", "versions"]
