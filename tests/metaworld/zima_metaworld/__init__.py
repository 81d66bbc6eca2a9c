"""zima on Meta-World: demonstrations, the Sawyer adapter and closed-loop evaluation.

A small harness around the ``metaworld`` package (MuJoCo, headless on CPU), used by the
README's Meta-World section and the CI smoke test:

- ``gen`` records Meta-World's scripted experts as MCAP episodes zima trains on
  (``sawyer_metaworld`` embodiment, three cameras, instruction text);
- ``eval`` drives a policy served by ``zima serve`` through ``openpi-client``;
- ``expert`` / ``random`` evaluate the reference policies without a server;
- ``bench`` measures the render cost.

Every evaluation ends with one JSON line on stdout.
"""

__version__ = "0.1.0"
