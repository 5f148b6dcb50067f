"""ecoshift plant simulator: the truck, its driver and traffic, as the controller's world.

Pure physics in one compiled kernel (:mod:`plant_sim.dynamics`), shared by the batched training
environment (:mod:`plant_sim.env`), the Gymnasium wrapper (:mod:`plant_sim.gym_env`) and the
single-vehicle plant that the CAN node runs (:mod:`plant_sim.vehicle`). See docs/plant.md.
"""
