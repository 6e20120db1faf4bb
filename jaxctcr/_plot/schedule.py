"""Figure of a delay schedule on its stability map. Takes ``ax=``, returns the handles, never computes."""

from __future__ import annotations

from .maps import MS, mark_points, plot_dominant_map


def plot_schedule(result, ax=None, quantity: str = "gamma", show_inherent: bool = True,
                  show_candidates: bool = False):
    """The global stage's map (gamma = -1/Re(s_dom) or Re(s_dom), unstable grey, the boundary
    Re(s_dom) = 0 in black) with the admissible quadrant tau_j >= inherent_j (dashed, up to the
    window's upper ends), the chosen point (star), its uncertainty box (robust schedules), the
    inherent point and, optionally, the refined candidates of every pocket. Axes in ms.

    Returns the map's handles plus ``admissible``, ``chosen``, ``box``, ``inherent``, ``candidates``.
    """
    from matplotlib.patches import Rectangle

    dmap = result.global_map
    if dmap is None:
        raise ValueError("ScheduleResult.plot needs a two-delay schedule (its global stage map is 2-D); "
                         f"this one has {len(result.tau)} delays")
    handles = plot_dominant_map(dmap, ax=ax, quantity=quantity)
    ax = handles["ax"]
    (i1, hi1), (i2, hi2) = (result.inherent[0], result.window[0, 1]), (result.inherent[1], result.window[1, 1])
    admissible = Rectangle((i1 * MS, i2 * MS), (hi1 - i1) * MS, (hi2 - i2) * MS, fill=False, ls="--",
                           lw=1.2, ec="tab:red", label="admissible: tau >= inherent")
    ax.add_patch(admissible)
    box = None
    if result.uncertainty is not None:
        d1, d2 = result.uncertainty
        box = Rectangle(((result.tau[0] - d1) * MS, (result.tau[1] - d2) * MS), 2 * d1 * MS, 2 * d2 * MS,
                        fill=False, lw=1.2, ec="tab:orange", label="uncertainty box")
        ax.add_patch(box)
    inherent = mark_points(ax, [result.inherent], None, marker="s", color="tab:red", ms=5,
                           label="inherent") if show_inherent else []
    candidates = []
    if show_candidates:
        pts = [c["tau"] for c in result.candidates]
        candidates = mark_points(ax, pts, None, marker="x", color="w", ms=6, label="refined candidates")
        for h in candidates[1:]:
            h.set_label("_nolegend_")
    chosen = mark_points(ax, [result.tau], None, marker="*", color="tab:orange", ms=12,
                         markeredgecolor="k", label="schedule")
    legend = ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    return {**handles, "admissible": admissible, "chosen": chosen, "box": box, "inherent": inherent,
            "candidates": candidates, "legend": legend}
