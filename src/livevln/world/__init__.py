"""The embedded world: MuJoCo apartments, occupancy and geodesics, episodes, navigation metrics."""
