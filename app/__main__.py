from fringescan.cli import main

raise SystemExit(main())
