"""The matte: its recipe (`recipe.MatteRecipe`), the Gray-code patterns and their manifest (`graycode`,
`manifest`), decoding frames into flow, valid, rho and mask (`decode`; `baseline`: the published recipe's decoder),
the `Matte` record and its files (`files`), the flow colour wheel (`flowviz`). Hands `files.Matte` and its EXRs to
`dataset` (the BOP writer) and, through `bop.read_matte`, to every reader.
"""
