"""Pictures of the batched simulator: top-down scenes and PNG snapshots (`scene`), videos with a
camera that follows the CAVs, GIF and MP4 (`video`). Depends on `safecav.sim` and matplotlib
only, so the envs (PettingZoo's `render()`) and the experiments can both use it."""
