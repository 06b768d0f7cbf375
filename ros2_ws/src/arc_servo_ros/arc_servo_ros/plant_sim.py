"""plant_sim node (placeholder; implemented later)."""


def main(args=None):
    raise SystemExit("not implemented yet")


if __name__ == "__main__":
    main()
