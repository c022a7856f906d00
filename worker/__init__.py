"""Everything that bakes: scene loading, the embree tracer, the integrator, the job graph, executors."""
