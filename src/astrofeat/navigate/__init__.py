"""Navigation along a trajectory: visual odometry (on board) and structure from motion (on the ground).

``astrofeat.navigate.navigate(sequence, methods, out)`` runs both for each method on a sequence dataset
(``astrofeat render --sequence``) and scores them against the true poses; see docs/navigation.md.
"""
from __future__ import annotations


def navigate(sequence, methods, out, cfg=None, log=print):
    """Odometry + SfM on ``sequence`` for every method; see :func:`astrofeat.navigate.run.navigate`."""
    from astrofeat.navigate.run import navigate as _navigate

    return _navigate(sequence, methods, out, cfg, log)
