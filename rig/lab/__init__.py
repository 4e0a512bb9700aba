"""Bench fleets on labgrid (docs/labgrid.md): the bench as labgrid resources, targets from
labgrid places (acquired and always released), and a whole lab on one machine (``rig lab
demo``) for CI and demos. Built on labgrid's own coordinator, exporter and client."""
