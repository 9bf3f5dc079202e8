from cvtstream.cli import main

main()
