"""Houses: a procedural stand-in for SUNCG (Fu et al. 2019; the paper's appendix B.2).

  classes.py  the 61 semantic classes (structure, room types, objects), one table.
  layout.py   floor plans: rooms, doors, furniture.
  render.py   first-person semantic panoramas by ray casting, [poses, 4, 24, 32].
  task.py     the grid x heading x held MDP, NAV / PICK tasks, rewards, the expert.
  patches.py  views as unique patches (the net's exact, cheap input); dataset.py, show.py.
  methods.py  the five methods and success rates: the family training and evaluation drive.
"""

from jmandril.envs.houses import classes, layout, render, task
from jmandril.envs.houses.layout import House, generate_house

__all__ = ["classes", "layout", "render", "task", "House", "generate_house"]
