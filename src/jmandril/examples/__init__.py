"""Examples that run from the installed package (`pip install 'jmandril[gym,plots]'`).

  python -m jmandril.examples.minigrid    a prior over intent for a MiniGrid family beside
                                          MaxEnt IRL from scratch, in about 7 minutes
"""
