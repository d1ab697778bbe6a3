"""Reading a Rerun recording back for the tests: entities and their timelines, the one blueprint's views.

Imported as ``_rrd`` by the test modules that check what a person sees at first open (needs rerun-sdk).
"""

from __future__ import annotations

from rerun.chunk import RrdReader


def entity_data(path):
    """Entity path -> {"timelines": timelines of its temporal rows, "static": bool, "names": series names}."""
    out = {}
    for ch in RrdReader(path).stream():
        e = out.setdefault(ch.entity_path, {"timelines": set(), "static": False, "names": set()})
        if ch.is_static:
            e["static"] = True
            batch = ch.to_record_batch()
            for col in ("SeriesLines:names", "SeriesPoints:names"):
                if col in batch.schema.names:
                    e["names"].update(v for cell in batch.column(col).to_pylist() if cell for v in cell)
        else:
            e["timelines"].update(ch.timeline_names)
    return out


def blueprint_views(path):
    """The one blueprint of the file: ``(timeline it opens on, [view dicts])``; each view has its class,
    origin, contents queries, whether its legend is shown, and its name and y range where the blueprint sets them."""
    reader = RrdReader(path)
    (store,) = reader.blueprints()
    views, timeline = {}, None
    for ch in reader.stream(store=store):
        batch = ch.to_record_batch()
        cols = batch.schema.names

        def last(col, whole=False):  # the last row's value (components are lists)
            value = [v for v in batch.column(col).to_pylist() if v is not None][-1]
            return value if whole else value[0]

        parts = ch.entity_path.strip("/").split("/")
        if parts[0] == "time_panel" and "TimePanelBlueprint:timeline" in cols:
            timeline = last("TimePanelBlueprint:timeline")
        if parts[0] != "view":
            continue
        v = views.setdefault(parts[1], {"legend": True, "queries": ["$origin/**"]})
        if "ViewBlueprint:class_identifier" in cols:
            v["class"] = last("ViewBlueprint:class_identifier")
            v["origin"] = last("ViewBlueprint:space_origin")
        if "ViewContents:query" in cols:
            v["queries"] = last("ViewContents:query", whole=True)
        if "ViewBlueprint:display_name" in cols:
            v["name"] = last("ViewBlueprint:display_name")
        if "PlotLegend:visible" in cols:
            v["legend"] = last("PlotLegend:visible")
        if "ScalarAxis:range" in cols:
            v["y_range"] = tuple(last("ScalarAxis:range"))
    return timeline, list(views.values())


def _matches(path, rule):
    return path == rule[:-3] or path.startswith(rule[:-2]) if rule.endswith("/**") else path == rule


def in_view(view, entities):
    """The entities a view's contents select (``+``/``-`` rules, ``$origin`` expanded, exclusions win)."""
    rules = [q.replace("$origin", view["origin"]).strip() for q in view["queries"]]
    plus = [r.lstrip("+ ") for r in rules if not r.startswith("-")]
    minus = [r[1:].strip() for r in rules if r.startswith("-")]
    return [e for e in entities if any(_matches(e, r) for r in plus) and not any(_matches(e, r) for r in minus)]
