# no loggers (`logger=null` on the command line means this)
