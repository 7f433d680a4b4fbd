"""The ``deflect`` commands, one module each: parse the arguments, call the library function
(:mod:`deflect_cli.pipeline`) that computes the result, write it (:mod:`deflect_cli.report`),
print. Heavy libraries are imported inside the commands, so ``deflect --help`` stays quick."""
