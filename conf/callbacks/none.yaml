# no callbacks (`callbacks=null` on the command line means this)
