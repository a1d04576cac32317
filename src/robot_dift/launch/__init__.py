"""Starting the project's commands inside a cluster allocation (Slurm): the distributed environment
(`launch.slurm`) and `robot-dift submit -- <command>` (`launch.submit`)."""
