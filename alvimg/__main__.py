from alvimg.cli import main

main()
