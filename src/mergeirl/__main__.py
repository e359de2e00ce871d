from mergeirl.cli import main

raise SystemExit(main())
