from icwm.cli import main

main()
