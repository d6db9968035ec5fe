//! Point-cloud operations shared by the simulator and the learner (voxel filter, agent frame, padding).
