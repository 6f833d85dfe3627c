"""Report folders: ``report.json``, ``report.md`` (tables), PNG figures and a self-contained
``report.html`` (figures embedded as base64, inline CSS, no network) that a CI artifact viewer
can open as is.

The folder is built in a temporary folder and moved into place when complete
(`lcest.atomic.atomic_directory`), so a reader never sees half a report.  The same tables feed
the Markdown and the HTML, so the two never disagree.
"""

from __future__ import annotations

import base64
import html
import logging
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from lcest import units
from lcest.report import bound_words, parameter_std_text, weak_parts
from lcest.results import ContactEstimate, LogEstimate

if TYPE_CHECKING:
    from collections.abc import Callable

    from numpy.typing import ArrayLike

    from lcest.estimate import EstimateOptions
    from lcest.geometry import Geometry
    from lcest.plots import ContactTrace
    from lcest.results import FloatArray

log = logging.getLogger(__name__)

#: Resolution of report figures: legible on screen, a few hundred kB per figure.
REPORT_DPI = 110


# --------------------------------------------------------------------------------------------
# Document model shared by the Markdown and HTML renderings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """A table: column headers and rows of already formatted cells."""

    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class FigureRef:
    """A figure file of the report folder and its caption."""

    file: str
    caption: str


@dataclass
class Section:
    """A heading with paragraphs, tables and figures, in that order."""

    title: str
    paragraphs: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[FigureRef] = field(default_factory=list)
    code: list[str] = field(default_factory=list)  # preformatted blocks, after tables
    code_language: str = "yaml"  # of the blocks, for Markdown fences


@dataclass
class Document:
    """A whole report."""

    title: str
    summary: list[str]
    sections: list[Section]


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def render_markdown(document: Document) -> str:
    """The report as GitHub-flavoured Markdown (figures linked by relative path)."""
    lines = [f"# {document.title}", ""]
    lines.extend(f"{p}\n" for p in document.summary)
    for section in document.sections:
        lines.extend([f"## {section.title}", ""])
        lines.extend(f"{p}\n" for p in section.paragraphs)
        for table in section.tables:
            lines.append("| " + " | ".join(_md_cell(h) for h in table.headers) + " |")
            lines.append("|" + "|".join("---" for _ in table.headers) + "|")
            lines.extend("| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows)
            lines.append("")
        for block in section.code:
            lines.extend([f"```{section.code_language}", block.rstrip("\n"), "```", ""])
        for figure in section.figures:
            lines.extend([f"![{figure.caption}]({figure.file})", "", f"*{figure.caption}*", ""])
    return "\n".join(lines).rstrip() + "\n"


_CSS = """
body { font-family: 'DejaVu Sans', Arial, sans-serif; margin: 2em auto; max-width: 1500px;
       color: #222; padding: 0 1em; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.6em 0 1.2em; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.55em; text-align: left; vertical-align: top; }
th { background: #eee; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.bad td { background: #fde8e8; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: 0.6em; overflow-x: auto;
      white-space: pre-wrap; }
"""

_NUMERIC = re.compile(r"^[\s+\-−]?[\d.]+(e[+-]?\d+)?( ?(mm|m|s|deg))?$|^undetermined$|^n/a$")


def render_html(document: Document, images: Mapping[str, bytes]) -> str:
    """A self-contained HTML page: ``images`` (file name -> PNG bytes) are embedded as base64."""
    esc = html.escape
    out = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(document.title)}</title>",
        f"<style>{_CSS}</style></head><body>",
        f"<h1>{esc(document.title)}</h1>",
    ]
    out.extend(f"<p>{esc(p)}</p>" for p in document.summary)
    for section in document.sections:
        out.append(f"<h2>{esc(section.title)}</h2>")
        out.extend(f"<p>{esc(p)}</p>" for p in section.paragraphs)
        for table in section.tables:
            out.append("<table><thead><tr>"
                       + "".join(f"<th>{esc(h)}</th>" for h in table.headers)
                       + "</tr></thead><tbody>")
            for row in table.rows:
                bad = any(c.startswith(("NO", "error")) for c in row)
                cells = "".join(
                    f'<td class="num">{esc(c)}</td>' if _NUMERIC.match(c) else f"<td>{esc(c)}</td>"
                    for c in row
                )
                out.append(f'<tr class="bad">{cells}</tr>' if bad else f"<tr>{cells}</tr>")
            out.append("</tbody></table>")
        out.extend(f"<pre>{esc(block)}</pre>" for block in section.code)
        for figure in section.figures:
            data = images.get(figure.file)
            if data is None:
                continue
            encoded = base64.b64encode(data).decode("ascii")
            out.append(f'<figure><img alt="{esc(figure.caption)}" '
                       f'src="data:image/png;base64,{encoded}">'
                       f"<figcaption>{esc(figure.caption)}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------------------------
# Formatting
# --------------------------------------------------------------------------------------------


def _mm(value: float) -> str:
    return units.mm(value, significant=True)


def _vec(values: ArrayLike, digits: int = 4) -> str:
    return units.vector(values, digits=digits)


def _slug(text: str) -> str:
    """A file-name-safe version of a log name."""
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(text).name).strip("._")
    return stem or "log"


#: Result fields that carry words for the reader (a verdict, a warning, a note, a reason):
#: every such field of a result and of the objects inside it is rendered, whatever its name
#: before the suffix, so a field added later (``misfit_note``, ``warnings``, ...) shows up in
#: the report without an edit here.
_WORDS_FIELD = re.compile(r"(^|_)(warning|warnings|note|notes|verdict|verdicts|message|reason"
                          r"|words|recommendation|identifiability)$")
#: Fields whose words are already in a table cell or carry no news on their own.
_WORDS_SKIP = frozenset({"message"})


def result_notes(obj: object, *, skip: frozenset[str] = _WORDS_SKIP, depth: int = 0) -> list[str]:
    """Every verdict, warning and note in ``obj`` (a result dataclass) and the dataclasses it
    holds (contacts, parameters, logs, confounds, ...), in field order, each once.

    A field counts when its name ends in one of `_WORDS_FIELD`'s words and it holds a non-empty
    string or a sequence of strings; so does a ``verdict()`` method's words.  Entries of nested
    objects are prefixed with the object's ``name``/``label``/``log`` when it has one, so the
    reader knows what they are about.
    """
    from dataclasses import fields, is_dataclass

    if depth > 3 or not is_dataclass(obj) or isinstance(obj, type):
        return []
    found: list[str] = []
    # a verdict computed from the fields (`lcest.fit.FitCheck.verdict`) counts as a field
    method = getattr(type(obj), "verdict", None)
    if callable(method):
        words = method(obj)
        if isinstance(words, str) and words.strip():
            found.append(words.strip())
    for f in fields(obj):
        value = getattr(obj, f.name, None)
        if _WORDS_FIELD.search(f.name) and f.name not in skip:
            if isinstance(value, str) and value.strip():
                found.append(value.strip())
            elif isinstance(value, (tuple, list)) and all(isinstance(v, str) for v in value):
                found.extend(v.strip() for v in value if v.strip())
            continue
        children = value if isinstance(value, (tuple, list)) else (value,)
        for child in children:
            if not is_dataclass(child) or isinstance(child, type):
                continue
            owner = next((str(getattr(child, k)) for k in ("label", "name", "log")
                          if isinstance(getattr(child, k, None), str)), "")
            owner = Path(owner).name if owner == getattr(child, "log", None) else owner
            for note in result_notes(child, skip=skip, depth=depth + 1):
                found.append(f"{owner}: {note}" if owner and not note.startswith(owner) else note)
    return list(dict.fromkeys(found))


def contact_row(result: LogEstimate, contact: ContactEstimate) -> tuple[str, ...]:
    """One table row: log, contact, estimate, std, residual, identifiability."""
    if contact.position is not None:
        where = _vec(contact.position) + " m"
        std = ", ".join(_mm(s) for s in contact.std)
    elif contact.plane is not None:
        where = f"plane n={_vec(contact.plane[0], 3)}, offset {contact.plane[1]:+.4f} m"
        std = parameter_std_text(contact.parameter_names, contact.std)
    elif contact.line is not None:
        where = f"line through {_vec(contact.line[0], 3)} m along {_vec(contact.line[1], 2)}"
        std = parameter_std_text(contact.parameter_names, contact.std)
    else:
        where, std = "n/a", "n/a"
    bound = bound_words(contact)
    if bound is not None and std != "n/a":
        std += f" (bound {bound})"
    verdict = ("yes" if contact.identifiable else "NO") + (
        "" if contact.converged else " (did not converge)")
    return (
        Path(result.log).name,
        contact.name,
        f"{contact.shape_type} on {contact.link} / {contact.environment}",
        where,
        std,
        _mm(contact.rms_residual),
        str(contact.samples_used) + (f" ({contact.downweighted} down-weighted)"
                                     if contact.downweighted else ""),
        verdict,
    )


ESTIMATE_HEADERS = ("log", "contact", "shape / environment", "estimate (world)",
                    "std (point: per world axis; plane, line: offsets and tilts; bound: Cramer-Rao, "
                    "joint noise only)", "rms residual", "samples",
                    "identifiable")


def estimate_sections(results: Sequence[LogEstimate]) -> list[Section]:
    """Summary table, per-contact identifiability details, warnings and errors."""
    rows: list[tuple[str, ...]] = []
    details: list[tuple[str, ...]] = []
    problems: list[str] = []
    for result in results:
        if result.error is not None:
            rows.append((Path(result.log).name, "", "", "", "", "", "0", f"error: {result.error}"))
            continue
        for contact in result.contacts:
            rows.append(contact_row(result, contact))
            weak_direction, weak_std = weak_parts(contact)
            details.append((
                Path(result.log).name, contact.name, units.number(contact.condition),
                _vec(contact.eigenvalues, 6) if contact.eigenvalues.size <= 4 else "...",
                weak_direction, weak_std, contact.identifiability,
            ))
        problems.extend(f"{Path(result.log).name}: {n}" for n in result_notes(result))
    overview = Section("Contacts", tables=[Table(ESTIMATE_HEADERS, tuple(rows))])
    observability = Section(
        "Observability",
        paragraphs=["Identifiability is decided from the spread of the motion (the eigenvalues "
                    "of the normal matrix S divided by the sample count), not from the standard "
                    "deviations: a robot at rest still prints a small std."],
        tables=[Table(("log", "contact", "condition of S", "eigenvalues of S / n",
                       "weakest direction", "std along it", "verdict"), tuple(details))],
    )
    sections = [overview, observability, *fit_sections(results)]
    if problems:
        sections.append(Section("Verdicts, warnings and notes", paragraphs=problems))
    from lcest.report import format_estimates

    sections.append(text_output_section("lcest estimate", format_estimates(results)))
    return sections


def text_output_section(command: str, text: str) -> Section:
    """The command's own text output, verbatim: whatever the text says, the report says."""
    return Section(f"Text output of {command}", paragraphs=[
        f"What {command} printed for this run, every verdict and warning included."],
        code=[text], code_language="text")


def fit_sections(results: Sequence[LogEstimate]) -> list[Section]:
    """The misfit test's verdict per contact (`lcest.fit`), when it ran on any."""
    from lcest.errors import Setting, spell

    rows = [
        (Path(result.log).name, contact.name, "yes" if contact.fit.consistent else "NO",
         _mm(contact.fit.smooth_rms), f"{contact.fit.statistic:.3g}",
         f"{contact.fit.p_value:.2g}", contact.fit.verdict())
        for result in results for contact in result.contacts if contact.fit is not None
    ]
    if not rows:
        return []
    return [Section(
        "Does the geometry fit?",
        paragraphs=[spell(
            "The residuals are tested against the joint-noise model: joint noise is independent "
            "from sample to sample, a wrong geometry or contact model leaves a part that is "
            "smooth in time (the lag-1 whiteness test of lcest.fit). A log that fails fails the "
            "quality gate (exit 3) unless ", Setting("allow_misfit"), ".")],
        tables=[Table(("log", "contact", "fits", "smooth part", "z", "p", "verdict"),
                      tuple(rows))],
    )]


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _write_figures(
    folder: Path, traces: Sequence[ContactTrace], dpi: int
) -> tuple[list[Section], dict[str, bytes]]:
    """Sensing and residual figures per log, one observability figure; their sections."""
    from lcest import plots

    images: dict[str, bytes] = {}
    sections: list[Section] = []
    by_log: dict[str, list[ContactTrace]] = {}
    for trace in traces:
        by_log.setdefault(trace.log, []).append(trace)
    options = plots.FigureOptions(dpi=dpi)
    used: set[str] = set()
    from lcest.progress import tracked

    for index, (log_path, group) in enumerate(
        tracked(by_log.items(), len(by_log), "drawing figures"), start=1
    ):
        slug = _slug(log_path)
        if slug in used:
            slug = f"{index:02d}_{slug}"
        used.add(slug)
        section = Section(f"Figures: {Path(log_path).name}")
        for kind, caption in (
            ("sensing", "Poses of the contact shape during the log (3-D, projected onto the "
                        "plane of motion, zoom on the estimate with its 95 % ellipsoid)."),
            ("residuals", "Distance between robot shape and environment per sample, and its "
                          "distribution against the noise model."),
        ):
            name = f"{kind}_{slug}.png"
            plots.render(kind, group, folder / name, options=options)
            images[name] = (folder / name).read_bytes()
            section.figures.append(FigureRef(name, f"{Path(log_path).name}: {caption}"))
        sections.append(section)
    if traces:
        name = "observability.png"
        plots.render("observability", traces, folder / name, options=options)
        images[name] = (folder / name).read_bytes()
        sections.append(Section("Figures: observability", figures=[FigureRef(
            name, "What each log's motion explored (how far it turned the shape, or moved the "
                  "contact over the environment) against the identifiability threshold in the "
                  "same unit, and the least constrained direction.")]))
    return sections, images


def write_report_folder(
    directory: str | os.PathLike[str],
    document: Document,
    data: Mapping[str, object],
    *,
    writer: Callable[[Path], tuple[list[Section], dict[str, bytes]]] | None = None,
) -> Path:
    """Write ``report.json`` (``data``), ``report.md`` and ``report.html`` into ``directory``.

    ``writer(folder) -> (sections, images)``, when given, is called inside the temporary folder
    to write figure files first; its sections are appended to the document.
    """
    from lcest.atomic import atomic_directory
    from lcest.report import dumps

    with atomic_directory(directory) as folder:
        # The temporary folder is created private (0700); a report is meant to be shared.
        umask = os.umask(0)
        os.umask(umask)
        folder.chmod(0o777 & ~umask)
        images: dict[str, bytes] = {}
        if writer is not None:
            sections, written = writer(folder)
            document.sections.extend(sections)
            images.update(written)
        (folder / "report.json").write_text(dumps(data) + "\n", encoding="utf-8")
        (folder / "report.md").write_text(render_markdown(document), encoding="utf-8")
        (folder / "report.html").write_text(render_html(document, images), encoding="utf-8")
    log.info("report written to %s", directory)
    return Path(directory)


def write_estimate_report(
    directory: str | os.PathLike[str],
    results: Sequence[LogEstimate],
    geometry: Geometry,
    options: EstimateOptions,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
    dpi: int = REPORT_DPI,
    reasons: Sequence[str] | None = None,
) -> Path:
    """The report folder of an ``lcest estimate`` run.

    ``results`` are the run's `LogEstimate` objects (failed logs included, they are listed);
    ``geometry`` and ``options`` are those the estimate used: the logs are read again to rebuild
    the poses and residuals the figures need.  ``truths`` optionally maps (log, contact) to a
    true environment point.  ``reasons``: the quality gate's failures, when the caller has them
    (see `lcest.report.estimate_document`).
    """
    from lcest import plots
    from lcest.report import estimate_document

    traces = plots.traces_for_results(results, geometry, options, truths=truths)
    ok = sum(1 for r in results if r.error is None)
    contacts = [c for r in results for c in r.contacts]
    summary = [
        f"{len(results)} log(s), {ok} estimated; {len(contacts)} contact estimate(s), "
        f"{sum(1 for c in contacts if c.identifiable)} identifiable. Geometry: "
        f"{geometry.path}. Positions are world-frame metres; std per world axis for points, "
        "as offsets (mm) and tilts (deg) for planes and lines.",
    ]
    document = Document("lcest estimate report", summary, estimate_sections(results))
    return write_report_folder(
        directory, document, estimate_document(results, reasons=reasons),
        writer=lambda folder: _write_figures(folder, traces, dpi),
    )
