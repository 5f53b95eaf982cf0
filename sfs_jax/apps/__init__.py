"""Applications built on the library: the command line (:mod:`.cli`, ``sfs-jax``; the command
bodies in :mod:`.commands`) and the rig analysis (:mod:`.rig`, ``sfs-jax rig``).  Nothing in
the library imports from here."""
