"""Plant emulator: robot arm models, disturbances and a fixed-step RK4 integrator."""
