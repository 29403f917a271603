"""What skelmorph leaves for people to read: result folders, pictures, HTML pages, tables.

* :mod:`.folder`: a registration's results folder (model, meshes, ``metrics.json``,
  ``history.json``, pictures), written all at once (:func:`write_registration`), and its
  terminal summary (:func:`print_summary`);
* :mod:`.figures`: PNG pictures of templates, registrations, error maps and convergence
  (matplotlib, headless);
* :mod:`.html`: one self-contained HTML page about a results folder (:func:`write_report`);
* :mod:`.tables`: plain-text tables for the terminal (:func:`format_table`).
"""

from __future__ import annotations

from .figures import (
    decimate_for_drawing,
    plot_convergence,
    render_error_map,
    render_registration,
    render_template,
    view_basis,
)
from .folder import print_summary, registration_metrics, write_registration
from .html import report_data, write_report
from .tables import format_table

__all__ = [
    "decimate_for_drawing",
    "format_table",
    "plot_convergence",
    "print_summary",
    "registration_metrics",
    "render_error_map",
    "render_registration",
    "render_template",
    "report_data",
    "view_basis",
    "write_registration",
    "write_report",
]
