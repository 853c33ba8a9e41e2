"""Labels of the report figures: a long recipe name is broken after its hyphens so that neighbouring
noise-box labels never overlap; short ones are kept as they were (the committed figures pin them)."""
from __future__ import annotations

from learn.report_figures import _box_label


def test_box_labels_put_the_recipe_on_its_own_lines_of_at_most_15_characters() -> None:
    assert _box_label("COIL") == "COIL"
    assert _box_label("COIL (smooth-expert)") == "COIL\n(smooth-expert)"
    assert _box_label("BC (smooth-ensemble)") == "BC\n(smooth-\nensemble)"
    label = _box_label("DAgger (smooth-ensemble-edge)")
    assert label == "DAgger\n(smooth-\nensemble-edge)"
    assert "".join(label.split("\n")[1:]) == "(smooth-ensemble-edge)"  # nothing lost or added
    assert all(len(line) <= 15 for line in label.split("\n")[1:])


def test_a_method_keeps_its_colour_in_every_recipe_row():
    from learn.report_figures import _method_colour

    names = ["BC", "DAgger", "DART", "COIL", "BC (edge)", "DAgger (edge)", "DART (edge)", "COIL (edge)", "COIL (lead-head)"]
    colours = {n: _method_colour(n, names) for n in names}
    assert len(set(colours[n] for n in names[:4])) == 4
    assert colours["COIL (lead-head)"] == colours["COIL (edge)"] == colours["COIL"]
    assert _method_colour("COIL (lead-head)", ["BC (edge)", "COIL (lead-head)"]) == _method_colour("COIL", ["BC", "COIL"])
