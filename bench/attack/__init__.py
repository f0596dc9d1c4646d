"""Issue 8 attack re-run: try every observation of issue 8 against a flying service, print a table.

    python -m bench.attack [--port 8113] [--stub-base-port 16300] [--only 1,2,...]
                           [--json PATH] [--budget-s 600]

Starts ``formation-gcs serve --stub 4 --scenario case2 --time-scale 1`` as a subprocess on
loopback, runs item 8 (replay of bad files; needs an idle mission) first, then starts the case2
mission and runs the other items while it flies (restarting the mission from ``holding`` when an
item needs it flying). Each item is short (seconds), bounded in count, and the whole run stops by
itself after ``--budget-s``. Everything goes to 127.0.0.1 only. A WebSocket monitor records
every state frame (tick stamps, modes, obstacles) and event, which the items read their figures
from: tick period = difference of the ``t`` stamps of consecutive state frames.

One module per attack family: :mod:`bench.attack.http` (items 1-4, 9),
:mod:`bench.attack.mavlink` (5-7), :mod:`bench.attack.files` (8); :mod:`bench.attack.common` holds
the row, the monitor and the helpers they share; ``__main__`` runs the items in order and prints
the table.
"""
