"""The published figures of the reference paper (its Tables 3-5), shown beside ours."""

TABLE3 = {  # SOC0 -> strategy -> (cost CNY, fuel L, gap to DP %)
    0.8: {"pdqn-td3": (26.61, 3.05, 6.6), "cdcs": (29.03, 3.28, 16.3), "dp": (24.96, 2.86, 0.0)},
    0.3: {"pdqn-td3": (31.50, 4.14, 3.9), "cdcs": (32.85, 4.34, 8.3), "dp": (30.32, 4.05, 0.0)},
}
IMPROVEMENT_OVER_CDCS = {0.8: 8.3, 0.3: 4.1}  # % cost reduction of PDQN-TD3 relative to CD-CS
TABLE4 = {  # clutch engagement share %
    0.8: {"pdqn-td3": 18.0, "cdcs": 8.5, "dp": 19.3},
    0.3: {"pdqn-td3": 25.2, "cdcs": 15.7, "dp": 21.4},
}
TABLE5 = {  # cycle label -> SOC0 -> strategy -> cost CNY
    "5xnedc": {0.8: {"pdqn-td3": 22.19, "cdcs": 23.39, "dp": 20.20},
               0.3: {"pdqn-td3": 26.37, "cdcs": 27.64, "dp": 25.19}},
    "3xcltc": {0.8: {"pdqn-td3": 17.04, "cdcs": 18.01, "dp": 15.48},
               0.3: {"pdqn-td3": 21.35, "cdcs": 22.57, "dp": 20.47}},
}
