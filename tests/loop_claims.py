"""What a loop report must say on every draw, shared by the loop tests on the mini scene
(tests/test_loop.py, tests/test_loop_last_bits.py) and on the analytic stand-in
(tests/test_loop_analytic.py)."""
import math

from tdem.loop import report as rp

STIFFENING = {"cortex_stiffness", "cortex_strength"}   # in-specimen effects that stiffen the curve


def assert_complete(rep):
    for key in ("effect", "parameters", "error_before", "candidates", "base", "leftover", "null_gate",
                "at_bound", "trigger_force_N", "contact_zero_mm"):
        assert key in rep, key
    assert rep["leftover"]["verdict"]
    for c in rep["candidates"]:
        assert c["verdict"] and "delta_chi2" in c and "size_range" in c, c["name"]
    if rep["effect"] is None:
        assert rep["error_after"] is None and rep["parameters"] == {}
    else:
        assert rep["error_after"]["fit"]["curve_nrmse"] >= 0
        named = next(c for c in rep["candidates"] if c["name"] == rep["effect"])
        assert named["verdict"] == "significant"
        for p in rep["parameters"].values():   # the stated interval holds the estimate
            lo, hi = p["interval"]["range"]
            assert (lo is None or lo <= p["value"]) and (hi is None or p["value"] <= hi), p
    text = rp.markdown(rep)
    assert "Null gate" in text and "trigger force" in text


def assert_not_confidently_wrong(rep, truth):
    """No named effect (first or second) has a stated interval that excludes what is true of it
    (``truth``: parameter -> planted size; any other parameter's truth is its absent value) by
    more than its own width on either side. A 95 % interval stretched to three times its width
    about its centre is a band of +-5.9 sd: a method whose intervals hold their level misses it
    on fewer than one draw in 10^8."""
    named = [(k, p["interval"]["range"], truth.get(k, p.get("absent_at"))) for k, p in rep["parameters"].items()]
    second = rep.get("second_effect")
    if second:   # its stated range: the sizes the data allow beside the first effect
        sr = rep["leftover"]["second_size_ranges"][second["name"]]
        cand = next(c for c in rep["candidates"] if c["name"] == second["name"])
        key = sr["parameter"]
        named.append((key, sr["range"], truth.get(key, cand["parameters"][key]["absent_at"])))
    for key, (lo, hi), true in named:
        if true is None:
            continue
        width = (hi - lo) if None not in (lo, hi) else math.inf
        assert (lo is None or lo - width <= true) and (hi is None or true <= hi + width), (key, lo, hi, true)


def assert_gain_answer(rep):
    """The one answer to a load cell that reads F (1 + g F / 1 N), which the catalogue does not
    hold (docs/loop.md, "An effect the catalogue lacks"). The gain acts on force alone and grows
    with it; on force-displacement curves that is a specimen that stiffens as it is loaded, so
    the loop may add nothing or an in-specimen stiffening (the cortex's stiffness or strength),
    but never a measuring-chain effect, which moves displacement (a frame, a toe) or the
    section (diameter, ellipse)."""
    assert_complete(rep)
    assert rep["effect"] in STIFFENING | {None}, rep["effect"]
    second = (rep.get("second_effect") or {}).get("name")
    assert second in STIFFENING | {None}, second
