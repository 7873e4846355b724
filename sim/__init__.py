"""The PyBullet plant: quadrotor + 1-DoF arm + inclined work surface, sensors, truth, HIL bridge."""
