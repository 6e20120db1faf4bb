"""Figure of a delay schedule on its stability map. Takes ``ax=``, returns the handles, never computes."""

from __future__ import annotations

from .maps import mark_points, plot_dominant_map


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
    handles = plot_dominant_map(dmap, ax=ax, quantity=quantity, title="delay schedule on its global map")
    ax = handles["ax"]
    scale = handles["scale"]                    # ms for windows under 1 s, else s
    (i1, hi1), (i2, hi2) = (result.inherent[0], result.window[0, 1]), (result.inherent[1], result.window[1, 1])
    admissible = Rectangle((i1 * scale, i2 * scale), (hi1 - i1) * scale, (hi2 - i2) * scale, fill=False, ls="--",
                           lw=1.2, ec="tab:red", label="admissible: tau >= inherent")
    ax.add_patch(admissible)
    box = None
    if result.uncertainty is not None:
        d1, d2 = result.uncertainty
        box = Rectangle(((result.tau[0] - d1) * scale, (result.tau[1] - d2) * scale), 2 * d1 * scale, 2 * d2 * scale,
                        fill=False, lw=1.2, ec="tab:orange", label="uncertainty box")
        ax.add_patch(box)
    inherent = mark_points(ax, [result.inherent], None, scale=scale, marker="s", color="tab:red", ms=5,
                           label="inherent") if show_inherent else []
    candidates = []
    if show_candidates:
        pts = [c["tau"] for c in result.candidates]
        candidates = mark_points(ax, pts, None, scale=scale, marker="x", color="w", ms=6, label="refined candidates")
        for h in candidates[1:]:
            h.set_label("_nolegend_")
    chosen = mark_points(ax, [result.tau], None, scale=scale, marker="*", color="tab:orange", ms=12,
                         markeredgecolor="k", label="schedule's optimum (chosen point)")
    mine = [admissible, *([box] if box is not None else []), *inherent, *candidates[:1], *chosen]
    legend = ax.legend(handles=[*handles["legend"].legend_handles, *mine], loc="upper left", fontsize=7,
                       framealpha=0.8)
    return {**handles, "admissible": admissible, "chosen": chosen, "box": box, "inherent": inherent,
            "candidates": candidates, "legend": legend}
